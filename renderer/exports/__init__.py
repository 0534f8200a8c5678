"""Exports that engines load as they are (`probebake export DIR --format ...`).

One module per format, each a function `export_FORMAT(bake, out_dir) -> ExportResult` over a
`renderer.sampling.BakeData` (plain numpy, no GL):

- `threejs`: three.js `LightProbeGrid` atlases (one RGBA float 3D texture per axis-aligned
  volume) + the bounds and resolution it needs + a loader module;
- `bevy`: Bevy irradiance volumes (HL2 ambient cubes, KTX2 RGB9E5) + the Transform of each;
- `gltf`: a glTF 2.0 document (`probes.gltf` + `probes.bin`) whose accessors glTF tooling reads.

`export_bake(bake_dir, fmt, out_dir)` reads a bake folder and writes one format into out_dir.
"""

from __future__ import annotations

from pathlib import Path

from .common import ExportResult, load_export_input

EXPORT_FORMATS = ("threejs", "bevy", "gltf")


def export_bake(bake_dir: Path | str, fmt: str, out_dir: Path | str) -> ExportResult:
    """Write format `fmt` of the bake in bake_dir into out_dir (created). ValueError on an
    unknown format or a folder that is not a bake."""
    if fmt not in EXPORT_FORMATS:
        raise ValueError(f"unknown export format {fmt!r}; one of {', '.join(EXPORT_FORMATS)}")
    bake_dir, out_dir = Path(bake_dir), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if fmt == "gltf":
        from .gltf import export_gltf

        return export_gltf(bake_dir, out_dir)
    bake = load_export_input(bake_dir)
    if fmt == "threejs":
        from .threejs import export_threejs

        return export_threejs(bake, out_dir)
    from .bevy import export_bevy

    return export_bevy(bake, out_dir)


__all__ = ["EXPORT_FORMATS", "ExportResult", "export_bake"]
