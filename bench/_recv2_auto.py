import numpy as np, sys
from tests import scenes
from renderer.raycast import EmbreeRayCaster
from renderer import auto_volumes as av
scene = scenes.window_room(ground=True)
tri = scene.triangles
lo, hi = tri.reshape(-1,3).min(0), tri.reshape(-1,3).max(0)
origin = (lo+hi)/2
tl = tri - origin
c = EmbreeRayCaster(tl)
dims, cell, enc, mostly, centres = av.enclosure_samples(c, lo-origin, hi-lo, 0.25)
print(dims, cell, enc.sum())
specs, rep = av.auto_volume_specs(tl, np.array([lo,hi]), origin, c, 8)
for s in specs: print(s)
print(rep)
