"""A partial MPM collection as files that travel: pack, split, join, unpack (docs/mpm.md, GPU windows).

The paper collection grows window by window on lent GPUs whose calls last minutes: each
window resumes the store committed under ``data/``, runs under a time budget, and returns
the grown store with its unit checkpoints (``<store>.units/``: the batch in flight). Those
travel as one ``.tar.gz`` (the store's chunks are already zstd-compressed, checkpoints
deflated) split into pieces of at most ``piece_mib`` MiB, because a call returns at most 8
files of 16 MiB (64 MiB together). ``pack`` writes the pieces and a manifest (sha256 of
every piece and of the whole, the store's content hash and counts, the window number);
``join`` checks and reassembles them; ``unpack`` extracts an archive (only regular files and
folders, under the destination). When the whole does not fit ``max_total_mib``, ``pack``
leaves out unit checkpoints, largest first, and names them in the manifest: their segments
restart (committed segments always travel).

``python -m pbdata.generators.mpm.archive pack|join|unpack|latest ...`` is what
``scripts/gpu_mpm.sh`` and ``scripts/mpm_partial.sh`` call. Nothing here imports newton.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import re
import sys
import tarfile
from collections.abc import Sequence
from pathlib import Path

from pbdata.errors import PbdataError
from pbdata.store import _LOCK, Store

MIB = 1 << 20
PIECE_MIB = 16
"""Largest returned file of a GPU call [MiB]."""
MAX_TOTAL_MIB = 63
"""All returned files of a call together, the manifest's few KiB included, stay under 64 MiB [MiB]."""
COMMIT_MAX_MB = 50
"""Largest archive committed under data/ [MB] (the repository's limit for one collection archive)."""
NAME = re.compile(r"^mpm-partial-w(\d+)$")


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(MIB), b""):
            h.update(block)
    return h.hexdigest()


def store_summary(store_path: Path) -> dict:
    """Content hash and counts of a store (``pbdata info``'s first lines), without newton."""
    s = Store.open(store_path)
    return {"content_hash": s.content_hash, "records": s.n_records, "episodes": s.n_episodes,
            "units": s.units_done, "planned_units": s.planned_units, "complete": s.complete,
            "generator": s.meta.get("generator"), "scale": s.config.get("scale"),
            "scenes_per_batch": s.config.get("scenes_per_batch", 1), "made_on": s.meta.get("made_on", [])}


def _members(store_path: Path) -> list[tuple[Path, str]]:
    """(file, name in the archive) for the store and its unit checkpoints, in a fixed order."""
    units = store_path.with_name(store_path.name + ".units")
    out = []
    for root in (store_path, units):
        if root.is_dir():
            for p in sorted(q for q in root.rglob("*") if q.is_file()):
                if p.suffix in (".tmp", ".partial") or p.name == _LOCK:
                    continue  # a half-written checkpoint or chunk, or the writer's lock
                out.append((p, str(p.relative_to(store_path.parent))))
    return out


def _tar(members: Sequence[tuple[Path, str]]) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz", compresslevel=6) as tar:
        for path, name in members:
            info = tar.gettarinfo(str(path), arcname=name)
            info.uid = info.gid = 0
            info.uname = info.gname = ""
            info.mtime = 0
            with open(path, "rb") as f:
                tar.addfile(info, f)
    return buf.getvalue()


def pack(store_path: str | Path, out_dir: str | Path, window: int, piece_mib: float = PIECE_MIB,
         max_total_mib: float = MAX_TOTAL_MIB, extra: dict | None = None) -> dict:
    """Write ``mpm-partial-wNN.tar.gz.000, .001, ...`` and ``mpm-partial-wNN.json`` into out_dir.

    Returns the manifest. Raises PbdataError when even the store without checkpoints exceeds
    ``max_total_mib``.
    """
    store_path, out_dir = Path(store_path), Path(out_dir)
    members = _members(store_path)
    units_prefix = store_path.name + ".units/"
    dropped: list[str] = []
    blob = _tar(members)
    while len(blob) > max_total_mib * MIB:
        ckpts = [(p.stat().st_size, i) for i, (p, n) in enumerate(members) if n.startswith(units_prefix)]
        if not ckpts:
            raise PbdataError(f"{store_path}: the store alone packs to {len(blob) / MIB:.1f} MiB, over the "
                              f"{max_total_mib} MiB a call returns")
        _, i = max(ckpts)
        dropped.append(members.pop(i)[1])
        blob = _tar(members)
    name = f"mpm-partial-w{window:02d}"
    out_dir.mkdir(parents=True, exist_ok=True)
    step = int(piece_mib * MIB)
    pieces = []
    for k in range(0, max(len(blob), 1), step):
        piece = out_dir / f"{name}.tar.gz.{k // step:03d}"
        piece.write_bytes(blob[k:k + step])
        pieces.append({"file": piece.name, "bytes": piece.stat().st_size, "sha256": sha256_of(piece)})
    manifest = {"name": name, "window": window, "archive": f"{name}.tar.gz", "bytes": len(blob),
                "sha256": hashlib.sha256(blob).hexdigest(), "pieces": pieces, "store": store_path.name,
                "summary": store_summary(store_path),
                "checkpoints": sorted(n for _, n in members if n.startswith(units_prefix) and n.endswith(".pkl")),
                "dropped_checkpoints": dropped, **(extra or {})}
    (out_dir / f"{name}.json").write_text(json.dumps(manifest, indent=2, sort_keys=True, default=str) + "\n")
    return manifest


def join(manifest_path: str | Path, out: str | Path | None = None) -> Path:
    """Check every piece named by a manifest and concatenate them into ``<archive>`` beside it (or ``out``)."""
    manifest_path = Path(manifest_path)
    m = json.loads(manifest_path.read_text())
    out = Path(out) if out is not None else manifest_path.with_name(m["archive"])
    h = hashlib.sha256()
    with open(out, "wb") as f:
        for p in m["pieces"]:
            piece = manifest_path.with_name(p["file"])
            if not piece.is_file():
                raise PbdataError(f"{piece}: missing piece of {m['archive']} (manifest {manifest_path})")
            if sha256_of(piece) != p["sha256"]:
                raise PbdataError(f"{piece}: sha256 differs from the manifest; the transfer is damaged")
            data = piece.read_bytes()
            h.update(data)
            f.write(data)
    if h.hexdigest() != m["sha256"]:
        raise PbdataError(f"{out}: joined archive's sha256 differs from the manifest")
    return out


def unpack(archive: str | Path, dest: str | Path) -> list[str]:
    """Extract an archive made by ``pack`` into ``dest``; returns the top-level names it held."""
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    with tarfile.open(archive, "r:gz") as tar:
        members = tar.getmembers()
        for m in members:
            if not (m.isfile() or m.isdir()):
                raise PbdataError(f"{archive}: member {m.name!r} is not a regular file or folder")
        tar.extractall(dest, filter="data")
    return sorted({m.name.split("/", 1)[0] for m in members})


def latest(data_dir: str | Path) -> Path | None:
    """The sidecar ``mpm-partial-wNN.json`` of the highest window in ``data_dir``, or None."""
    found = [(int(NAME.match(p.stem).group(1)), p) for p in Path(data_dir).glob("mpm-partial-w*.json")
             if NAME.match(p.stem)]
    return max(found)[1] if found else None


def check_committed(sidecar: str | Path) -> Path:
    """The archive a committed sidecar names, after checking its size and sha256."""
    sidecar = Path(sidecar)
    m = json.loads(sidecar.read_text())
    archive = sidecar.with_name(m["archive"])
    if not archive.is_file():
        raise PbdataError(f"{archive}: named by {sidecar} but missing")
    if sha256_of(archive) != m["sha256"]:
        raise PbdataError(f"{archive}: sha256 differs from {sidecar}")
    return archive


def _main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m pbdata.generators.mpm.archive", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("pack", help="store + checkpoints -> pieces and a manifest")
    a.add_argument("store")
    a.add_argument("out_dir")
    a.add_argument("--window", type=int, required=True)
    a.add_argument("--piece-mib", type=float, default=PIECE_MIB)
    a.add_argument("--max-total-mib", type=float, default=MAX_TOTAL_MIB)
    a.add_argument("--extra", default="{}", help="JSON object merged into the manifest")
    j = sub.add_parser("join", help="check and concatenate the pieces a manifest names")
    j.add_argument("manifest")
    j.add_argument("--out")
    u = sub.add_parser("unpack", help="extract an archive")
    u.add_argument("archive")
    u.add_argument("dest")
    lt = sub.add_parser("latest", help="print the newest committed sidecar in a folder (exit 1: none)")
    lt.add_argument("data_dir")
    c = sub.add_parser("check", help="check a committed archive against its sidecar; print the archive path")
    c.add_argument("sidecar")
    args = p.parse_args(argv)
    try:
        if args.cmd == "pack":
            m = pack(args.store, args.out_dir, args.window, args.piece_mib, args.max_total_mib, json.loads(args.extra))
            print(json.dumps({k: m[k] for k in ("name", "bytes", "dropped_checkpoints")} | {
                "pieces": len(m["pieces"]), "records": m["summary"]["records"], "units": m["summary"]["units"]}))
        elif args.cmd == "join":
            print(join(args.manifest, args.out))
        elif args.cmd == "unpack":
            print("\n".join(unpack(args.archive, args.dest)))
        elif args.cmd == "latest":
            found = latest(args.data_dir)
            if found is None:
                return 1
            print(found)
        else:
            print(check_committed(args.sidecar))
    except PbdataError as e:
        print(f"archive: error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    os.umask(0o022)
    sys.exit(_main())
