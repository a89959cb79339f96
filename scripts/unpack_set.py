"""Join, check and unpack one carried package set (scripts/gpu_wheels.sh) into a site folder.

Usage: python scripts/unpack_set.py STAGE_XZ NAME SITE

STAGE_XZ holds the pieces ``NAME.tar.xz.partNN`` with ``SHA256SUMS.parts`` (every piece) and
``SHA256SUMS.packs`` (every joined pack). Each piece and the joined pack are checked against
their sha256 before anything is unpacked; the tar is extracted with tarfile's "data" filter
(no absolute paths, links out of SITE or device files). Exit 1 with one line naming what is
missing or damaged.
"""

from __future__ import annotations

import hashlib
import lzma
import sys
import tarfile
from pathlib import Path


def _sums(path: Path) -> dict[str, str]:
    """{file name: sha256} of a ``sha256sum`` listing."""
    return {name: digest for digest, name in (line.split() for line in path.read_text().splitlines() if line.strip())}


def unpack(xz: Path, name: str, site: Path) -> int:
    pack = f"{name}.tar.xz"
    for listing in ("SHA256SUMS.parts", "SHA256SUMS.packs"):
        if not (xz / listing).exists():
            raise SystemExit(f"{xz / listing}: missing (carry it with the first piece)")
    want = _sums(xz / "SHA256SUMS.parts")
    pieces = sorted(p for p in want if p.startswith(pack + ".part"))
    missing = [p for p in pieces if not (xz / p).exists()]
    if not pieces or missing:
        raise SystemExit(f"{pack}: pieces not staged yet: {' '.join(missing) or 'all'}")
    h = hashlib.sha256()
    joined = xz / pack
    with open(joined, "wb") as out:
        for p in pieces:
            data = (xz / p).read_bytes()
            if hashlib.sha256(data).hexdigest() != want[p]:
                raise SystemExit(f"{xz / p}: sha256 differs from SHA256SUMS.parts (damaged in transit: carry it again)")
            h.update(data)
            out.write(data)
    if h.hexdigest() != _sums(xz / "SHA256SUMS.packs").get(pack):
        raise SystemExit(f"{pack}: joined sha256 differs from SHA256SUMS.packs (pieces of two builds: rerun gpu_wheels.sh)")
    site.mkdir(parents=True, exist_ok=True)
    with lzma.open(joined) as f, tarfile.open(fileobj=f, mode="r|") as t:
        t.extractall(site, filter="data")
    joined.unlink()
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 4:
        raise SystemExit("usage: python scripts/unpack_set.py STAGE_XZ NAME SITE")
    sys.exit(unpack(Path(sys.argv[1]), sys.argv[2], Path(sys.argv[3])))
