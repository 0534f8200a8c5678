"""Artifact storage shared by the API and every worker: scenes and bake outputs.

One small interface (`LocalStorage`) over a directory, which may be a local folder (the embedded
default: the data dir) or a mount every machine of a farm sees (NFS, a Docker volume), selected by
`PROBEBAKE_STORAGE_DIR`. An object store can be added later behind the same methods.

Layout:

    scenes/<sha256>/...         an uploaded scene (see service.scenes), written once by the API
    bakes/<output_id>/...       a finished bake's files, published once by a worker
    bakes/.tmp/<id>-<token>/    a bake being written (renamed into bakes/ when complete)

Publishing is idempotent by the bake's output id: a bake whose outputs are already published (an
earlier attempt finished writing, then its worker died before recording it) keeps the files it has,
so a bake run twice writes its files once.
"""

from __future__ import annotations

import errno
import os
import shutil
import uuid
from pathlib import Path

COMPLETE_MARKER = "manifest.json"


class LocalStorage:
    """Scenes and bake outputs under one directory (local, or a shared mount)."""

    def __init__(self, root: Path):
        self.root = Path(root)

    def ensure(self) -> None:
        for sub in ("scenes", "bakes", "bakes/.tmp"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)

    # ---- scenes --------------------------------------------------------------------------------

    def scene_dir(self, scene_id: str) -> Path:
        return self.root / "scenes" / scene_id

    def scene_file(self, scene_id: str, entry: str) -> Path:
        return self.scene_dir(scene_id) / entry

    def has_scene(self, scene_id: str, entry: str) -> bool:
        return self.scene_file(scene_id, entry).exists()

    def put_scene(self, staging: Path, scene_id: str, entry: str) -> None:
        """Move a complete scene folder into place once (a concurrent identical upload that stored
        it first wins; a folder left incomplete is replaced)."""
        final = self.scene_dir(scene_id)
        final.parent.mkdir(parents=True, exist_ok=True)
        if (final / entry).exists():
            return
        if final.exists():
            shutil.rmtree(final, ignore_errors=True)
        try:
            _move_in(staging, final)
        except OSError:
            if not (final / entry).exists():
                raise

    # ---- bakes ---------------------------------------------------------------------------------

    def bake_dir(self, output_id: str) -> Path:
        return self.root / "bakes" / output_id

    def bake_complete(self, output_id: str) -> bool:
        return (self.bake_dir(output_id) / COMPLETE_MARKER).is_file()

    def new_bake_staging(self, bake_id: str, token: str) -> Path:
        """An empty folder to write one attempt of a bake into (older attempts' leftovers removed)."""
        tmp_root = self.root / "bakes" / ".tmp"
        tmp_root.mkdir(parents=True, exist_ok=True)
        for stale in tmp_root.glob(f"{bake_id}-*"):
            shutil.rmtree(stale, ignore_errors=True)
        path = tmp_root / f"{bake_id}-{token}"
        path.mkdir()
        return path

    def publish_bake(self, staging: Path, output_id: str) -> bool:
        """Rename a written bake into place. False (staging discarded) when complete outputs of
        this bake are already there: the earlier attempt's files are kept, byte for byte."""
        final = self.bake_dir(output_id)
        if self.bake_complete(output_id):
            shutil.rmtree(staging, ignore_errors=True)
            return False
        if final.exists():  # an incomplete folder (removed by hand or cut short): replace it
            shutil.rmtree(final)
        _move_in(staging, final)
        return True


def _move_in(src: Path, final: Path) -> None:
    """Rename `src` to `final`; across file systems (a local staging folder, a shared mount) copy it
    beside `final` first, so that `final` still appears only complete."""
    try:
        os.replace(src, final)
    except OSError as exc:
        if exc.errno != errno.EXDEV:
            raise
        beside = final.with_name(f".{final.name}.{uuid.uuid4().hex[:8]}")
        shutil.copytree(src, beside)
        os.replace(beside, final)
        shutil.rmtree(src, ignore_errors=True)
