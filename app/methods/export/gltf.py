"""glTF 2.0 (.gltf + .bin + PNG textures) of the exported surface, written with json and numpy.

The material maps eq. 1 onto glTF's metallic-roughness model with KHR_materials_specular
(app/methods/export/gltf_brdf.py); the estimated values themselves travel as the application-specific vertex
attributes _RHO_D, _RHO_S, _SIGMA and _FLAGS (float32; flags are integers below 2**24, exact in float32) and as
the EXR textures beside the file. TEXCOORD_0 is the surface's UV: glTF counts v from the first row of an image,
and the textures are stored row 0 first. refscan's z-up frame is turned to glTF's y-up by the node's rotation.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.methods.export.gltf_brdf import SPECULAR_COLOR_FACTOR, GltfMaterial, gltf_material
from app.methods.export.surface import ExportSurface
from app.methods.export.textures import from_bytes, srgb_decode, srgb_encode, to_bytes, write_png
from app.session.atomic import write_bytes, write_text

# glTF enums (glTF 2.0 specification, 5.1.2 / 5.26)
FLOAT, UNSIGNED_INT = 5126, 5125
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963
NEAREST, REPEAT, CLAMP_TO_EDGE = 9728, 10497, 33071
TRIANGLES = 4
# Rotation (x, y, z, w) of -90 degrees about x: refscan's +z (the rotation axis) becomes glTF's +y (up).
Z_UP_TO_Y_UP = (-np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5))
# Texture files of the material (in the textures folder).
BASE_COLOR_PNG, METALLIC_ROUGHNESS_PNG, SPECULAR_PNG = "base_color.png", "metallic_roughness.png", "specular.png"


@dataclass(frozen=True)
class GltfTextures:
    """The material's 8-bit images [R, C, k] and the factors the file multiplies them by."""

    base_color: np.ndarray          # uint8 RGB, sRGB-encoded
    metallic_roughness: np.ndarray  # uint8 RGB, linear: G roughness, B metallic (0)
    specular: np.ndarray            # uint8 RGBA: RGB sRGB-encoded F0 / w, A linear w / specular_factor
    specular_factor: float          # KHR_materials_specular specularFactor (the largest w)


def encode_material(m: GltfMaterial) -> GltfTextures:
    """The material maps [R, C, ...] as the PNG textures and factors of the file."""
    w_top = float(np.max(m.specular)) if m.specular.size else 0.0
    factor = w_top if w_top > 0 else 1.0
    mr = np.zeros(m.roughness.shape + (3,), np.uint8)
    mr[..., 1] = to_bytes(m.roughness)
    spec = np.concatenate([to_bytes(srgb_encode(m.specular_color)), to_bytes(m.specular / factor)[..., None]], -1)
    return GltfTextures(to_bytes(srgb_encode(m.base_color)), mr, spec, factor)


def decode_material(t: GltfTextures) -> GltfMaterial:
    """What a glTF viewer reads back from the textures and factors (the inverse of encode_material, quantised)."""
    return GltfMaterial(base_color=srgb_decode(from_bytes(t.base_color)),
                        roughness=from_bytes(t.metallic_roughness[..., 1]),
                        specular_color=srgb_decode(from_bytes(t.specular[..., :3])),
                        specular=from_bytes(t.specular[..., 3]) * t.specular_factor)


def surface_material(s: ExportSurface) -> GltfMaterial:
    """The glTF material of the surface's parameter maps [R, C, ...]."""
    return gltf_material(s.maps["rho_d"], s.maps["rho_s"], s.maps["sigma"])


def _buffer(arrays: list[tuple[str, np.ndarray, int, str]]) -> tuple[bytes, list[dict], list[dict], dict]:
    """Pack (name, array, target, accessor type) into one buffer: bytes, bufferViews, accessors, name -> index."""
    blob, views, accessors, index = bytearray(), [], [], {}
    for name, a, target, kind in arrays:
        a = np.ascontiguousarray(a)
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": a.nbytes, "target": target})
        acc = {"bufferView": len(views) - 1, "componentType": UNSIGNED_INT if a.dtype == np.uint32 else FLOAT,
               "count": int(a.shape[0]), "type": kind}
        if name == "POSITION":
            acc["min"], acc["max"] = a.min(axis=0).tolist(), a.max(axis=0).tolist()
        accessors.append(acc)
        index[name] = len(accessors) - 1
        blob += a.tobytes()
        blob += b"\0" * (-len(blob) % 4)
    return bytes(blob), views, accessors, index


def gltf_document(s: ExportSurface, stem: str, textures: str, t: GltfTextures, extras: dict) -> tuple[dict, bytes]:
    """The glTF JSON document and its binary buffer."""
    f32 = np.float32
    blob, views, accessors, idx = _buffer([
        ("POSITION", s.vertices.astype(f32), ARRAY_BUFFER, "VEC3"),
        ("NORMAL", s.normals.astype(f32), ARRAY_BUFFER, "VEC3"),
        ("TEXCOORD_0", s.uv.astype(f32), ARRAY_BUFFER, "VEC2"),
        ("_RHO_D", s.rho_d.astype(f32), ARRAY_BUFFER, "VEC3"),
        ("_RHO_S", s.rho_s.astype(f32), ARRAY_BUFFER, "VEC3"),
        ("_SIGMA", s.sigma.astype(f32), ARRAY_BUFFER, "SCALAR"),
        ("_FLAGS", s.flags.astype(f32), ARRAY_BUFFER, "SCALAR"),
        ("indices", s.faces.astype(np.uint32).reshape(-1), ELEMENT_ARRAY_BUFFER, "SCALAR"),
    ])
    attributes = {k: v for k, v in idx.items() if k != "indices"}
    images = [BASE_COLOR_PNG, METALLIC_ROUGHNESS_PNG, SPECULAR_PNG]
    doc = {
        "asset": {"version": "2.0", "generator": "refscan export"},
        "extensionsUsed": ["KHR_materials_specular"],
        "scene": 0, "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": "refscan_surface", "rotation": list(Z_UP_TO_Y_UP)}],
        "meshes": [{"name": "refscan_surface", "primitives": [
            {"attributes": attributes, "indices": idx["indices"], "material": 0, "mode": TRIANGLES}]}],
        "materials": [{
            "name": "refscan_rig",
            "pbrMetallicRoughness": {"baseColorTexture": {"index": 0}, "metallicFactor": 0.0, "roughnessFactor": 1.0,
                                     "metallicRoughnessTexture": {"index": 1}},
            "extensions": {"KHR_materials_specular": {
                "specularFactor": t.specular_factor, "specularTexture": {"index": 2},
                "specularColorFactor": [SPECULAR_COLOR_FACTOR] * 3, "specularColorTexture": {"index": 2}}},
            "extras": extras}],
        "samplers": [{"magFilter": NEAREST, "minFilter": NEAREST, "wrapS": REPEAT, "wrapT": CLAMP_TO_EDGE}],
        "images": [{"uri": f"{textures}/{name}", "mimeType": "image/png"} for name in images],
        "textures": [{"sampler": 0, "source": k} for k in range(len(images))],
        "buffers": [{"uri": f"{stem}.bin", "byteLength": len(blob)}],
        "bufferViews": views, "accessors": accessors,
    }
    return doc, blob


def write_gltf(folder: Path, stem: str, s: ExportSurface, textures: str, t: GltfTextures, extras: dict
               ) -> tuple[str, ...]:
    """Write stem.gltf, stem.bin and the material's PNGs t (under folder/textures), atomically; returns the names."""
    (folder / textures).mkdir(parents=True, exist_ok=True)
    for name, pixels in ((BASE_COLOR_PNG, t.base_color), (METALLIC_ROUGHNESS_PNG, t.metallic_roughness),
                         (SPECULAR_PNG, t.specular)):
        write_png(folder / textures / name, pixels)
    doc, blob = gltf_document(s, stem, textures, t, extras)
    write_bytes(folder / f"{stem}.bin", blob)
    write_text(folder / f"{stem}.gltf", json.dumps(doc, indent=1) + "\n")
    return (f"{stem}.gltf", f"{stem}.bin", *(f"{textures}/{n}" for n in (BASE_COLOR_PNG, METALLIC_ROUGHNESS_PNG,
                                                                          SPECULAR_PNG)))
