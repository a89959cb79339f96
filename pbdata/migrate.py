"""Schema migrations: upgrade a store of an older schema version into a new store.

``MIGRATIONS`` maps a schema version to ``(next version, function)``; ``migrate`` applies them
in order from the source's version up to ``pbdata.schema.SCHEMA_VERSION``. The source is never
modified: its keys are copied byte for byte into a temporary directory beside ``out`` (from a
directory, a zip or an fsspec URL, one key at a time), each step rewrites that copy, the content
hash is recomputed from the episode digests under the new version, and the copy is renamed to
``out``. ``meta["provenance"]`` of the new store gains one entry naming the operation and the
parent's content hash and version.

A step is ``fn(group, meta) -> meta``: ``group`` is the copy's root group open for writing and
``meta`` its ``pilebelief`` attributes at the old version; the step rewrites arrays (and, when
record bytes change, ``episodes/digest`` with ``pbdata.store.episode_digest``) and returns the
attributes of the next version (``schema_version`` is set by ``migrate``). Every schema change
ships its step here and a test migrating the committed store of the old version in
``tests/data/`` (see tests/data/README.md).
"""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Callable
from pathlib import Path

import numpy as np
import zarr

from pbdata.errors import StoreError
from pbdata.schema import SCHEMA_VERSION
from pbdata.store import Store, _check_writable, code_version, content_hash, copy_keys, read_only_refusal

Migration = Callable[[zarr.Group, dict], dict]

# from version -> (to version, step). Empty while 1.0 is the only schema version there has been.
MIGRATIONS: dict[str, tuple[str, Migration]] = {}


def chain(version: str, where: Path | str = "store") -> list[tuple[str, str, Migration]]:
    """The steps [(from, to, fn)] from ``version`` to SCHEMA_VERSION; [] when already current.
    Raise StoreError for a version no chain leads from (unknown, or newer than this pbdata)."""
    steps: list[tuple[str, str, Migration]] = []
    v = version
    while v != SCHEMA_VERSION:
        if v not in MIGRATIONS or len(steps) > len(MIGRATIONS):
            known = ", ".join(sorted(MIGRATIONS)) or "none"
            raise StoreError(f"{where}: schema version {version} cannot be migrated: this pbdata reads "
                             f"{SCHEMA_VERSION} and migrates from {known}; read it with the pbdata release that wrote it")
        to, fn = MIGRATIONS[v]
        steps.append((v, to, fn))
        v = to
    return steps


def migrate(src: str | os.PathLike, out: str | os.PathLike) -> tuple[Store, list[str]]:
    """Write ``src`` (a directory, .zip or fsspec URL of any known schema version) upgraded to
    SCHEMA_VERSION as the new directory store ``out``; return (the new store opened, the versions
    passed through, e.g. ["0.9", "1.0"], or ["1.0"] for a store already current, which is copied
    unchanged with the same content hash). Nothing is written when a check fails."""
    if (refusal := read_only_refusal(out)) is not None:
        raise StoreError(refusal.replace("(--out DIR.zarr)", "(--out NEW.zarr)"))
    loc, group = Store._open_group(src)
    meta = dict(group.attrs["pilebelief"])
    version = str(meta.get("schema_version"))
    steps = chain(version, loc)
    out = Path(out)
    if out.exists():
        raise StoreError(f"{out}: already exists; choose another --out (migrate never overwrites)")
    _check_writable(out)
    tmp = out.with_name(f".{out.name}.{uuid.uuid4().hex[:8]}.partial")
    try:
        copy_keys(group.store, tmp)
        new = zarr.open_group(zarr.storage.LocalStore(tmp), mode="r+")
        for _old, to, fn in steps:
            meta = dict(fn(new, meta), schema_version=to)
        digests = np.asarray(new["episodes/digest"][: int(meta["committed"]["episodes"])])
        meta["content_hash"] = content_hash(digests, SCHEMA_VERSION)
        meta["provenance"] = [*meta.get("provenance", []), {
            "operation": "migrate", "arguments": {}, "from_version": version, "to_version": SCHEMA_VERSION,
            "parents": [{"content_hash": group.attrs["pilebelief"]["content_hash"], "schema_version": version,
                         "location": str(loc)}],
            "code_version": code_version(),
        }]
        new.attrs["pilebelief"] = meta
        os.rename(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return Store.open(out), [version] + [to for _, to, _ in steps]
