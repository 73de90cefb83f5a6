"""Load the MJCF stored in a demo's `model_file` (robosuite, MimicGen, LIBERO, robomimic), safely.

A recorded model names its meshes and textures by the absolute paths of the recording machine's install
(`.../site-packages/robosuite/models/assets/...`). Each such path is re-pointed to a local asset root: the
part after the last path component named like the root (`robosuite`, `libero`) is looked up under it, as
robosuite's own `edit_model_xml` does for its install. Asset roots come from the caller, the
`ROCODA_ASSET_ROOTS` environment variable (paths separated by `os.pathsep`) or, without importing them,
the installed `robosuite` and `libero` packages (robosuite's asset files need none of its code:
`pip install --no-deps robosuite==1.5.2` puts them on disk).

A dataset from the internet is untrusted: after re-pointing, every file the model would read (meshes,
textures, height fields, skins, included XML) must lie under an asset root. An absolute path elsewhere, a
`..` escape or an `<include>` outside the roots is refused with a `ModelFileError` naming it, so opening a
dataset never pulls an arbitrary file of the user's machine into a scene or a render.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path

import mujoco

ENV_VAR = "ROCODA_ASSET_ROOTS"
PACKAGES = ("robosuite", "libero")
DIR_ATTRS = ("meshdir", "texturedir", "assetdir")
MAX_INCLUDE_DEPTH = 8

_model_cache: dict[str, mujoco.MjModel] = {}


class ModelFileError(ValueError):
    """A model_file that cannot be loaded: missing or refused assets, invalid XML, a MuJoCo compile error."""


def asset_roots(extra: Sequence[str | os.PathLike] | None = None) -> list[Path]:
    """The directories a model may read files from, in the order they are tried."""
    roots: list[Path] = [Path(p) for p in (extra or [])]
    roots += [Path(p) for p in os.environ.get(ENV_VAR, "").split(os.pathsep) if p]
    for package in PACKAGES:
        try:
            spec = importlib.util.find_spec(package)  # finds the package without running its code
        except (ImportError, ValueError):
            spec = None
        if spec is not None and spec.submodule_search_locations:
            roots += [Path(p) for p in spec.submodule_search_locations]
    out: list[Path] = []
    for r in roots:
        r = r.expanduser().resolve()
        if r.is_dir() and r not in out:
            out.append(r)
    return out


def prepare_xml(xml: str, roots: Sequence[Path], *, where: str = "model_file") -> str:
    """The model with every file it reads re-pointed under `roots` and checked; raises ModelFileError."""
    try:
        root = ET.fromstring(xml)
    except ET.ParseError as e:
        raise ModelFileError(f"{where}: not valid XML ({e})") from None
    if root.tag != "mujoco":
        raise ModelFileError(f"{where}: expected an MJCF model (<mujoco> root), got <{root.tag}>")
    roots = [Path(r).resolve() for r in roots]
    _expand(root, roots, where, depth=0)
    compiler_dirs = dict.fromkeys(DIR_ATTRS, "")
    for compiler in root.iter("compiler"):
        for a in DIR_ATTRS:
            if a in compiler.attrib:
                compiler_dirs[a] = compiler.attrib.pop(a)  # every path below becomes absolute
    for el in root.iter():
        for attr, value in list(el.attrib.items()):
            if not attr.startswith("file"):
                continue
            base = _base_dir(el.tag, compiler_dirs)
            el.set(attr, str(_locate(value, base, roots, where, el.tag)))
    return ET.tostring(root, encoding="unicode")


def load_model(xml: str, roots: Sequence[Path] | None = None, *, where: str = "model_file") -> mujoco.MjModel:
    """A compiled model of a recorded `model_file`, cached by content and roots within this process."""
    roots = asset_roots() if roots is None else [Path(r) for r in roots]
    key = hashlib.sha256((xml + "\0" + os.pathsep.join(map(str, roots))).encode()).hexdigest()
    model = _model_cache.get(key)
    if model is None:
        prepared = prepare_xml(xml, roots, where=where)
        try:
            model = mujoco.MjModel.from_xml_string(prepared)
        except ValueError as e:
            raise ModelFileError(f"{where}: MuJoCo cannot compile the model: {e}") from None
        match_recording_physics(model)
        _model_cache[key] = model
    return model


def match_recording_physics(model: mujoco.MjModel) -> None:
    """Step as the MuJoCo 3.x the data was recorded with: MuJoCo 4 makes several contact points per
    convex mesh pair by default (multi-CCD), which MuJoCo 3 did only when asked. robosuite's Robotiq 85
    linkage is held together by such mesh contacts, so with them its fingers open wider and a replay
    of the recorded actions no longer grasps."""
    flag = getattr(mujoco.mjtDisableBit, "mjDSBL_MULTICCD", None)
    if flag is not None:
        model.opt.disableflags |= int(flag)


def model_key(xml: str) -> str:
    return hashlib.sha256(xml.encode()).hexdigest()[:16]


def _base_dir(tag: str, dirs: dict[str, str]) -> str:
    if tag == "mesh" or tag == "skin" or tag == "hfield":
        return dirs["meshdir"] or dirs["assetdir"]
    if tag == "texture":
        return dirs["texturedir"] or dirs["assetdir"]
    return dirs["assetdir"]


def _locate(value: str, base: str, roots: Sequence[Path], where: str, tag: str) -> Path:
    """The local file a recorded path refers to, under one of `roots`."""
    raw = Path(base) / value if base and not os.path.isabs(value) else Path(value)
    if not roots:
        raise ModelFileError(
            f"{where}: <{tag}> reads {value!r} but no asset root is known; install the recording "
            f"framework's assets (e.g. `pip install --no-deps robosuite==1.5.2`) or name a folder with "
            f"{ENV_VAR}=DIR or the asset_roots argument"
        )
    tried = []
    for r in roots:
        candidates = []
        parts = raw.parts
        # The part after the last component named like the root (robosuite's own re-pointing rule).
        for i in range(len(parts) - 1, -1, -1):
            if parts[i] == r.name:
                candidates.append(r.joinpath(*parts[i + 1 :]))
                break
        if not raw.is_absolute():
            candidates.append(r / raw)
        for c in candidates:
            resolved = c.resolve()
            tried.append(str(resolved))
            if not resolved.is_relative_to(r):
                raise ModelFileError(
                    f"{where}: <{tag}> path {value!r} escapes the asset root {r} (resolves to {resolved}); "
                    f"refused"
                )
            if resolved.is_file():
                return resolved
    if raw.is_absolute() and not any(r.name in raw.parts for r in roots):
        raise ModelFileError(
            f"{where}: <{tag}> reads {value!r}, outside every asset root ({', '.join(map(str, roots))}); "
            f"refused (a model may only read files under its asset roots)"
        )
    raise ModelFileError(
        f"{where}: <{tag}> file {Path(value).name!r} ({value}) is not under any asset root "
        f"({', '.join(map(str, roots))}); tried {tried}. Install the recording framework's assets "
        f"(e.g. `pip install --no-deps robosuite==1.5.2`) or name the folder with {ENV_VAR}=DIR or the "
        f"asset_roots argument"
    )


def _expand(root: ET.Element, roots: Sequence[Path], where: str, depth: int) -> None:
    """Replace every <include file=...> by the children of the included model, after checking its path."""
    if depth > MAX_INCLUDE_DEPTH:
        raise ModelFileError(f"{where}: includes nest deeper than {MAX_INCLUDE_DEPTH}")
    while True:
        found = next(((p, c) for p in root.iter() for c in p if c.tag == "include"), None)
        if found is None:
            return
        parent, child = found
        path = _locate(child.attrib.get("file", ""), "", roots, where, "include")
        try:
            included = ET.fromstring(path.read_text())
        except ET.ParseError as e:
            raise ModelFileError(f"{where}: included file {path} is not valid XML ({e})") from None
        _expand(included, roots, where, depth + 1)
        at = list(parent).index(child)
        parent.remove(child)
        for j, grandchild in enumerate(list(included)):
            parent.insert(at + j, grandchild)
