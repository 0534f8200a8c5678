"""The probe-sphere debug views' data (shaders/preview_probes.*): an icosphere mesh and one
record per probe (position, radius, state colour, SH), in numpy."""

from __future__ import annotations

import numpy as np

from ..sampling import VolumeData

STATE_COLORS = np.array([[0.10, 0.80, 0.20], [0.95, 0.80, 0.10], [0.45, 0.45, 0.45], [0.90, 0.10, 0.10]],
                        np.float32)  # valid, relocated, inactive, invalid
SPHERE_RADIUS = 0.12      # of the volume's smallest cell size


def sphere_mesh(subdivisions: int = 2) -> np.ndarray:
    """(3 F, 3) float32 unit-sphere triangle corners (an icosphere)."""
    t = (1 + 5 ** 0.5) / 2
    verts = [np.array(v, float) for v in [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t),
                                            (0, -1, -t), (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]]
    faces = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
             (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5), (2, 4, 11),
             (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    tris = np.array([[verts[i] for i in f] for f in faces])
    for _ in range(subdivisions):
        a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
        ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
        tris = np.concatenate([np.stack(x, 1) for x in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
    tris /= np.linalg.norm(tris, axis=2, keepdims=True)
    return tris.reshape(-1, 3).astype(np.float32)



def probe_sphere_records(volumes: list[VolumeData], origin: np.ndarray | None = None) -> np.ndarray:
    """(P, 11, 4) float32 DebugProbe records of every volume's probes, in volume order:
    [0] position (relative to `origin`, None: the world origin), sphere radius; [1] state colour,
    state; [2:11] radiance SH (rgb)."""
    shift = np.zeros(3) if origin is None else np.asarray(origin, np.float64)
    records = []
    for v in volumes:
        n = len(v.positions)
        rec = np.zeros((n, 11, 4), np.float32)
        rec[:, 0, :3] = np.asarray(v.positions, np.float64) - shift
        rec[:, 0, 3] = SPHERE_RADIUS * float(v.cell_size.min())
        rec[:, 1, :3] = STATE_COLORS[np.minimum(v.state, 3)]
        rec[:, 1, 3] = v.state
        rec[:, 2:, :3] = v.sh
        records.append(rec)
    return np.concatenate(records)
