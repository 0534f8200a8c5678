import numpy as np
from tests import scenes
from renderer.raycast import EmbreeRayCaster
from renderer import auto_volumes as av
for name in ("cornell_room", "furnished_house", "two_rooms", "sun_over_closed_room"):
    f = getattr(scenes, name, None)
    if f is None: continue
    scene = f()
    tri = scene.triangles
    lo, hi = tri.reshape(-1,3).min(0), tri.reshape(-1,3).max(0)
    origin = (lo+hi)/2
    c = EmbreeRayCaster(tri - origin)
    for label, fn in (("old", lambda size: float(np.max(size))/32), ("new", av.sample_cell)):
        orig = av.sample_cell
        av.sample_cell = fn
        specs, rep = av.auto_volume_specs(tri-origin, np.array([lo,hi]), origin, c, 8)
        av.sample_cell = orig
        print(name, label, hi-lo, rep["sample_dims"], [(s["name"], np.round(s.get("min", s.get("center")),2).tolist(), s["resolution"]) for s in specs])
