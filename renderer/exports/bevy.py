"""Bevy irradiance volume export (bevy_pbr light_probe/irradiance_volume.wgsl).

How Bevy reads a volume (from its shader): the voxel texture is (Rx, 2 Ry, 3 Rz) texels; the
volume is the unit cube [-0.5, 0.5]^3 of the entity's Transform, split into Rx x Ry x Rz cells
sampled at their centres (`stp = clamp((unit_pos + 0.5) * R, 0.5, R - 0.5)`, hardware
trilinear); the three z slabs [0, Rz) [Rz, 2Rz) [2Rz, 3Rz) hold the X, Y and Z axes of an HL2
ambient cube, the +axis colour in rows [0, Ry) and the -axis colour in rows [Ry, 2Ry)
(`neg_offset = 0.5` where N < 0); the result is sum_i N_i^2 C_i(sign N_i), times the
`intensity`, and Bevy multiplies it by the diffuse colour: it is irradiance / pi.

So each of our probes becomes one voxel (R = our resolution), the volume's Transform is our box
grown by half a cell (translation = centre, rotation = our quaternion, scale = full size of the
cell-centred box) and C(+-axis) = E(+-axis) / pi from our windowed SH, clamped at 0. File: one
KTX2 per volume (VK_FORMAT_E5B9G9R9_UFLOAT_PACK32, one level, no supercompression, the same
data format descriptor as Bevy's own Example.vxgi.ktx2), bevy.json (transforms), a Rust
snippet."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from ..sampling import BakeData, VolumeData
from ..sh import LAMBERT, sh_basis
from .common import ExportResult, cell_centred_half_extents, engine_sh, lattice_sh

VK_FORMAT_E5B9G9R9_UFLOAT_PACK32 = 123
KTX2_IDENTIFIER = b"\xabKTX 20\xbb\r\n\x1a\n"
AXES = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [0, 0, 1.0], [0, 0, -1.0]])
RGB9E5_MAX = (511.0 / 512.0) * 2.0 ** 16


def ambient_cube(vol: VolumeData, sh: np.ndarray | None = None) -> np.ndarray:
    """(nz, ny, nx, 6, 3) float64 C(+x, -x, +y, -y, +z, -z) = E(axis) / pi, clamped at 0."""
    grid = lattice_sh(vol, engine_sh(vol) if sh is None else sh)
    y = sh_basis(AXES) * LAMBERT                                     # (6, 9)
    return np.maximum(np.einsum("ak,zyxkc->zyxac", y, grid) / np.pi, 0.0)


def bevy_voxels(cube: np.ndarray) -> np.ndarray:
    """(nz, ny, nx, 6, 3) ambient cubes -> (3 nz, 2 ny, nx, 3) texels in Bevy's layout (z slowest)."""
    nz, ny, nx = cube.shape[:3]
    out = np.zeros((3 * nz, 2 * ny, nx, 3))
    for axis in range(3):
        out[axis * nz:(axis + 1) * nz, :ny] = cube[:, :, :, 2 * axis]
        out[axis * nz:(axis + 1) * nz, ny:] = cube[:, :, :, 2 * axis + 1]
    return out


def encode_rgb9e5(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) float -> (...,) uint32 E5B9G9R9 (EXT_texture_shared_exponent: N 9, B 15, round)."""
    c = np.clip(np.nan_to_num(np.asarray(rgb, np.float64)), 0.0, RGB9E5_MAX)
    maxc = c.max(axis=-1)
    exp = np.maximum(-16, np.floor(np.log2(np.maximum(maxc, 2.0 ** -40)))) + 1 + 15
    scale = 2.0 ** (exp - 15 - 9)
    grown = np.floor(maxc / scale + 0.5) >= 512
    exp = np.where(grown, exp + 1, exp)
    scale = np.where(grown, scale * 2, scale)
    m = np.floor(c / scale[..., None] + 0.5).astype(np.uint32)
    return (m[..., 0] | (m[..., 1] << 9) | (m[..., 2] << 18) | (exp.astype(np.uint32) << 27)).astype(np.uint32)


def decode_rgb9e5(packed: np.ndarray) -> np.ndarray:
    p = np.asarray(packed, np.uint32)
    scale = 2.0 ** ((p >> 27).astype(np.float64) - 15 - 9)
    return np.stack([(p & 511), (p >> 9) & 511, (p >> 18) & 511], axis=-1) * scale[..., None]


def _dfd_rgb9e5() -> bytes:
    """KTX2 basic data format descriptor for E5B9G9R9 (Khronos Data Format spec, as Bevy's file)."""
    samples = b""
    for channel, offset in ((0, 0), (1, 9), (2, 18)):
        for bit_offset, bit_length, ctype, lower, upper in ((offset, 8, channel, 0, 8448),
                                                           (27, 4, channel | 0x20, 15, 31)):
            samples += struct.pack("<HBB4BII", bit_offset, bit_length, ctype, 0, 0, 0, 0, lower, upper)
    block = struct.pack("<IHH4B4B8B", 0, 2, 24 + len(samples), 1, 1, 1, 0, 0, 0, 0, 0, 4, 0, 0, 0, 0, 0, 0, 0)
    block += samples
    return struct.pack("<I", 4 + len(block)) + block


def write_ktx2_rgb9e5(path: Path, texels: np.ndarray) -> None:
    """texels (depth, height, width, 3) float -> a KTX2 3D texture, one level, RGB9E5."""
    depth, height, width = texels.shape[:3]
    data = encode_rgb9e5(texels).astype("<u4").tobytes()
    dfd = _dfd_rgb9e5()
    kv_key = b"KTXwriter\0probebake\0"
    kvd = struct.pack("<I", len(kv_key)) + kv_key
    kvd += b"\0" * ((-len(kvd)) % 4)
    header_len = 12 + 9 * 4 + 4 * 4 + 2 * 8 + 3 * 8
    dfd_offset = header_len
    kvd_offset = dfd_offset + len(dfd)
    level_offset = kvd_offset + len(kvd)
    level_offset += (-level_offset) % 4
    head = KTX2_IDENTIFIER + struct.pack("<9I", VK_FORMAT_E5B9G9R9_UFLOAT_PACK32, 4, width, height, depth, 0, 1, 1, 0)
    head += struct.pack("<4I2Q", dfd_offset, len(dfd), kvd_offset, len(kvd), 0, 0)
    head += struct.pack("<3Q", level_offset, len(data), len(data))
    blob = head + dfd + kvd
    blob += b"\0" * (level_offset - len(blob))
    path.write_bytes(blob + data)


def bevy_transform(vol: VolumeData) -> dict:
    half = cell_centred_half_extents(vol)
    q = np.asarray(vol.quaternion, np.float64)
    return {"translation": [float(v) for v in vol.center], "rotation": [float(v) for v in q / np.linalg.norm(q)],
            "scale": [float(2 * v) for v in half]}


RUST_SNIPPET = """// One entity per volume of bevy.json (Bevy 0.13+: LightProbe + IrradianceVolume).
use bevy::pbr::irradiance_volume::IrradianceVolume;
use bevy::pbr::LightProbe;
use bevy::prelude::*;

fn spawn_probebake_volume(commands: &mut Commands, assets: &AssetServer, file: &str,
                          translation: Vec3, rotation: Quat, scale: Vec3) {
    commands.spawn((
        Transform { translation, rotation, scale },
        LightProbe,
        IrradianceVolume { voxels: assets.load(file.to_string()), intensity: 1.0, ..default() },
    ));
}
// e.g. spawn_probebake_volume(&mut commands, &asset_server, "probes/v0.ktx2",
//      Vec3::from_array(t.translation), Quat::from_array(t.rotation), Vec3::from_array(t.scale));
"""


def export_bevy(bake: BakeData, out_dir: Path) -> ExportResult:
    volumes, skipped, files = [], [], []
    for i, vol in enumerate(bake.volumes):
        if vol.captured_count == 0:
            skipped.append({"volume": i, "reason": "no captured probes (the bake skipped this volume)"})
            continue
        name = f"v{i}.ktx2"
        nx, ny, nz = (int(v) for v in vol.resolution)
        write_ktx2_rgb9e5(out_dir / name, bevy_voxels(ambient_cube(vol)))
        volumes.append({"volume": i, "name": vol.name, "file": name, "resolution": [nx, ny, nz],
                        "texture_size": [nx, 2 * ny, 3 * nz], "transform": bevy_transform(vol),
                        "intensity": 1.0})
        files.append(name)
    doc = {"format": "Bevy irradiance volume (KTX2, RGB9E5, ambient cube per voxel)",
           "volumes": volumes, "skipped": skipped,
           "values": "C(+-axis) = E(+-axis) / pi (Bevy multiplies by the diffuse colour), linear, our light units",
           "layout": "texture (Rx, 2Ry, 3Rz): z slabs X, Y, Z axes; rows [0, Ry) +axis, [Ry, 2Ry) -axis",
           "transform": "the unit cube [-0.5, 0.5]^3 maps to the volume; voxel centres are our probes"}
    (out_dir / "bevy.json").write_text(json.dumps(doc, indent=2))
    (out_dir / "irradiance_volume.rs").write_text(RUST_SNIPPET)
    return ExportResult("bevy", ["bevy.json", "irradiance_volume.rs", *files], skipped)
