import sys, tempfile
from pathlib import Path
import numpy as np
from bench import receivers as R
from renderer.sampling import load_bake, sample_irradiance
from tests import scenes
rng = np.random.default_rng(7)
cornell = scenes.cornell_room(point_light=False)
pts, nrm, e_ref, e_l2 = R.receiver_set(cornell, ([-0.999, 0.0, -0.999], [0.999, 2.0, 0.999]), 1 << 15, 512, rng)
k = int(sys.argv[1]) if len(sys.argv) > 1 else 8
with tempfile.TemporaryDirectory() as tmp:
    out, _, _ = R.timed_bake(cornell, [{"min": [-1, 0, -1], "max": [1, 2, 1], "resolution": [k, 3 * k // 4, k]}], Path(tmp))
    e = sample_irradiance(load_bake(out), pts, nrm)
sq = ((e - e_ref) ** 2).sum(1)
tot = sq.sum()
m = e_ref.mean()
order = np.argsort(sq)[::-1][:25]
print("total rel", np.sqrt(tot / 3 / len(e)) / m)
for i in order:
    print(np.round(pts[i], 3), np.round(nrm[i], 2), "share %.3f" % (sq[i] / tot), "e/ref", np.round(e[i].mean() / e_ref[i].mean(), 3), "l2/ref", np.round(e_l2[i].mean() / e_ref[i].mean(), 3), "ref/m %.2f" % (e_ref[i].mean() / m))
