import numpy as np
from tests import scenes
from renderer.raycast import EmbreeRayCaster
from renderer import auto_volumes as av
for win in ((1.4, 2.6, 1.0, 2.0), (1.0, 3.0, 0.8, 2.2), (0.5, 3.5, 0.5, 2.5)):
    scene = scenes.window_room(window=win, ground=True)
    tri = scene.triangles
    lo, hi = tri.reshape(-1,3).min(0), tri.reshape(-1,3).max(0)
    origin = (lo+hi)/2
    c = EmbreeRayCaster(tri - origin)
    specs, rep = av.auto_volume_specs(tri-origin, np.array([lo,hi]), origin, c, 8)
    print(win, rep["enclosed_samples"], [(s["name"], np.round(s.get("min", s.get("center")),2).tolist(), np.round(s.get("max", [0]),2).tolist(), s["resolution"]) for s in specs])
