"""three.js `LightProbeGrid` export (the pinned `three` package's
examples/jsm/lighting/LightProbeGridWebGL.js and lightprobes_pars_fragment.glsl.js).

How three.js lays the grid out (read from that source):
- the grid is an axis-aligned box split into nx x ny x nz cells with one probe at each cell's
  centre (`getProbePosition`: min + (i + 0.5) size / n), so the box is our lattice grown by half a
  cell on each side; `boundingBox` (min, max) and `resolution` are the uniforms it needs;
- one RGBA float 3D texture of nx x ny x 7 (nz + 2) texels: seven sub-volumes stacked along z,
  each one padding slice (a copy of its first data slice), nz data slices, one padding slice (a
  copy of its last); texel data x fastest, then y, then z;
- sub-volume t holds floats 4t .. 4t + 3 of the 9 RGB coefficients flattened and padded with a
  0: (c0.rgb, c1.r) (c1.gb, c2.rg) (c2.b, c3.rgb) (c4.rgb, c5.r) (c5.gb, c6.rg) (c6.b, c7.rgb)
  (c8.rgb, 0);
- the coefficients are radiance L_lm in our basis and order (its evaluation multiplies by
  A_l Y_lm: 0.886227 = pi Y00, ...), so ours go in as they are (with the deringing window
  applied, as our sampler applies it).
Only axis-aligned volumes fit (three.js grids have no rotation); rotated ones are skipped and
listed. Files: lightprobegrid.json (volumes, bounds, resolution, where each atlas lies in the
.bin), lightprobegrid.bin (float32 little-endian atlases), LightProbeGridLoader.js (loader)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from ..sampling import BakeData, VolumeData
from .common import ExportResult, cell_centred_half_extents, engine_sh, is_axis_aligned, lattice_sh

LOADER = Path(__file__).with_name("LightProbeGridLoader.js")
THREE_VERSION = "0.187.0"


def threejs_atlas(vol: VolumeData, sh: np.ndarray | None = None) -> np.ndarray:
    """(7 (nz + 2), ny, nx, 4) float32: the atlas texels, z slowest (Data3DTexture order)."""
    grid = lattice_sh(vol, engine_sh(vol) if sh is None else sh)          # (nz, ny, nx, 9, 3)
    nz, ny, nx = grid.shape[:3]
    flat = np.concatenate([grid.reshape(nz, ny, nx, 27), np.zeros((nz, ny, nx, 1))], axis=-1)
    packed = flat.reshape(nz, ny, nx, 7, 4)
    atlas = np.zeros((7, nz + 2, ny, nx, 4), np.float32)
    for t in range(7):
        atlas[t, 1:nz + 1] = packed[:, :, :, t]
        atlas[t, 0] = packed[0, :, :, t]
        atlas[t, nz + 1] = packed[nz - 1, :, :, t]
    return atlas.reshape(7 * (nz + 2), ny, nx, 4)


def threejs_bounds(vol: VolumeData) -> tuple[np.ndarray, np.ndarray]:
    """(min, max) world box of the grid (probes at the cell centres)."""
    half = cell_centred_half_extents(vol)
    return vol.center - half, vol.center + half


def export_threejs(bake: BakeData, out_dir: Path) -> ExportResult:
    volumes, skipped, chunks = [], [], []
    offset = 0
    for i, vol in enumerate(bake.volumes):
        if not is_axis_aligned(vol):
            skipped.append({"volume": i, "reason": "rotated: three.js LightProbeGrid boxes are axis-aligned"})
            continue
        if vol.captured_count == 0:
            skipped.append({"volume": i, "reason": "no captured probes (the bake skipped this volume)"})
            continue
        atlas = threejs_atlas(vol)
        raw = atlas.astype("<f4").tobytes()
        lo, hi = threejs_bounds(vol)
        nx, ny, nz = (int(v) for v in vol.resolution)
        volumes.append({
            "volume": i, "name": vol.name, "priority": vol.priority,
            "boundsMin": [float(v) for v in lo], "boundsMax": [float(v) for v in hi],
            "resolution": [nx, ny, nz],
            "atlas": {"byteOffset": offset, "byteLength": len(raw), "width": nx, "height": ny,
                      "depth": 7 * (nz + 2), "format": "RGBA", "type": "float32 little-endian",
                      "order": "x fastest, then y, then z (Data3DTexture)"},
        })
        chunks.append(raw)
        offset += len(raw)
    doc = {
        "format": "three.js LightProbeGrid atlas",
        "three_version": THREE_VERSION,
        "buffer": {"uri": "lightprobegrid.bin", "byteLength": offset},
        "volumes": volumes,
        "skipped": skipped,
        "layout": "7 sub-volumes of nz + 2 slices along z (padding, nz data, padding); sub-volume t holds "
                  "floats 4t..4t+3 of (c0.rgb c1.rgb ... c8.rgb, 0); probes at cell centres of boundsMin..boundsMax",
        "sh": "radiance L_lm, real orthonormal L2, order (0,0) (1,-1) (1,0) (1,1) (2,-2) (2,-1) (2,0) (2,1) (2,2), "
              "Y1-1 ~ y, Y10 ~ z, Y11 ~ x (three.js's order); deringing window applied",
        "punctual_direct_included": bool(bake.manifest.get("conventions", {}).get("punctual_direct_included", False)),
        "loader": "LightProbeGridLoader.js: loadProbeGrids(url) -> LightProbeGridWebGL[] to add to the scene",
    }
    (out_dir / "lightprobegrid.bin").write_bytes(b"".join(chunks))
    (out_dir / "lightprobegrid.json").write_text(json.dumps(doc, indent=2))
    shutil.copyfile(LOADER, out_dir / "LightProbeGridLoader.js")
    return ExportResult("threejs", ["lightprobegrid.json", "lightprobegrid.bin", "LightProbeGridLoader.js"],
                        skipped)
