"""Which glTF versions and extensions the loader reads, and the check of a document's
`asset` and `extensionsUsed` / `extensionsRequired` against them."""

from __future__ import annotations

from renderer.gltf.checks import as_dict, as_list, as_str
from renderer.scene_types import SceneError

# Extensions whose data this loader reads (or that need nothing from it).
SUPPORTED_EXTENSIONS = frozenset({
    "KHR_texture_transform",
    "KHR_materials_emissive_strength",
    "KHR_lights_punctual",
    "EXT_mesh_gpu_instancing",
    "KHR_mesh_quantization",
    "EXT_texture_webp",
    "EXT_lights_image_based",   # its specular cube map (else irradiance SH) as the sky (gltf/image_based.py)
})
# Extensions that only change shading a Lambert light transport does not model.
IGNORED_EXTENSIONS = frozenset({
    "KHR_materials_sheen", "KHR_materials_clearcoat", "KHR_materials_specular",
    "KHR_materials_ior", "KHR_materials_iridescence", "KHR_materials_anisotropy",
    "KHR_materials_unlit", "KHR_materials_transmission", "KHR_materials_volume",
    "KHR_materials_dispersion", "KHR_materials_diffuse_transmission",
    "KHR_materials_variants",
})
COMPRESSION_EXTENSIONS = frozenset({
    "KHR_draco_mesh_compression", "EXT_meshopt_compression", "KHR_meshopt_compression",
})


def check_asset_and_extensions(gltf: dict, warnings: list[str]) -> None:
    """Refuse glTF 1.x, compressed geometry and unknown required extensions; warn (append
    to `warnings`) about used extensions that are ignored."""
    asset = as_dict(gltf.get("asset"), "asset")
    version = as_str(asset.get("version"), "asset.version")
    if not version.startswith("2."):
        raise SceneError(f"glTF version {version!r} is not supported (need 2.x)")
    used = [as_str(e, "extensionsUsed[]") for e in as_list(gltf.get("extensionsUsed", []), "extensionsUsed")]
    required = [as_str(e, "extensionsRequired[]")
                for e in as_list(gltf.get("extensionsRequired", []), "extensionsRequired")]
    for name in sorted(set(used) | set(required)):
        if name in COMPRESSION_EXTENSIONS:
            raise SceneError(f"compressed geometry ({name}) is not supported: export without "
                             "Draco / meshopt compression")
    unsupported = [e for e in required if e not in SUPPORTED_EXTENSIONS | IGNORED_EXTENSIONS]
    if unsupported:
        raise SceneError("required glTF extension(s) not supported: " + ", ".join(unsupported))
    ignored = sorted({e for e in used + required if e not in SUPPORTED_EXTENSIONS})
    if ignored:
        warnings.append("glTF extensions ignored (they do not change diffuse light "
                        "transport, or are unknown): " + ", ".join(ignored))
