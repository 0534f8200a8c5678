import sys, tempfile, json
from pathlib import Path
import numpy as np
from bench import sky
from renderer import auto_volumes as av
from renderer.environment import Environment
rng = np.random.default_rng(11)
constant = Environment.constant(sky.SKY_COLOR)
rec = sky.room_receivers(constant, 1 << 13, int(sys.argv[1]) if len(sys.argv) > 1 else 96, rng)
modes = sys.argv[2].split(",") if len(sys.argv) > 2 else ["old", "new", "box8"]
with tempfile.TemporaryDirectory() as tmp:
    work = Path(tmp)
    for mode in modes:
        orig = av.sample_cell
        if mode == "old":
            av.sample_cell = lambda size: float(np.max(size)) / 32
        vol = {**sky.ROOM_BOX, "resolution": [8, 6, 8]} if mode == "box8" else "auto"
        r = sky.window_room(f"auto {mode}", {"color": sky.SKY_COLOR}, constant, work, "default", 0, rec, volume=vol)
        av.sample_cell = orig
        print(mode, {k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items() if k != "timings"}, flush=True)
