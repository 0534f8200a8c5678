import sys, tempfile, time
from pathlib import Path
import numpy as np
from bench import receivers as R
from tests import scenes
cases = sys.argv[1].split(",")
rng = np.random.default_rng(7)
rays, count = 1 << 15, 512
cornell = scenes.cornell_room(point_light=False)
house = scenes.furnished_house()
t = time.time()
cr = R.receiver_set(cornell, ([-0.999, 0.0, -0.999], [0.999, 2.0, 0.999]), rays, count, rng)
hr = R.receiver_set(house, ([0.0, 0.0, 0.0], [6.0, 3.0, 5.0]), rays, count, rng)
print("refs", round(time.time() - t, 1), flush=True)
with tempfile.TemporaryDirectory() as tmp:
    work = Path(tmp)
    for c in cases:
        if c[0] == "c" and c[1:].isdigit():
            k = int(c[1:])
            row = R.receiver_case(c, cornell, [{"min": [-1, 0, -1], "max": [1, 2, 1], "resolution": [k, 3 * k // 4, k]}], cr, "default", work)
        elif c == "cauto":
            row = R.receiver_case(c, cornell, "auto", cr, "default", work)
        elif c == "hauto":
            row = R.receiver_case(c, house, "auto", hr, "default", work)
        e = row["errors"]
        print(c, row["captured"], row["bake_seconds"], {k: (round(v["rel_rms"], 4), round(v["bias"], 4)) for k, v in e.items() if isinstance(v, dict)}, flush=True)
