"""Build the Blender add-on's zip, an extension that Blender 4.2 and later installs (Edit > Preferences >
Get Extensions > Install from Disk, or ``blender --command extension install-file -r user_default ZIP``).

    python clients/blender/build.py [--out dist]

Writes ``dist/meshtex-blender-VERSION.zip`` (the manifest's version) and prints its path. The zip is
the same bytes for the same files (fixed times, sorted names)."""

from __future__ import annotations

import argparse
import re
import sys
import zipfile
from pathlib import Path

ADDON = Path(__file__).resolve().parent / "meshtex"


def build(out: Path) -> Path:
    manifest = (ADDON / "blender_manifest.toml").read_text()
    version = re.search(r'^version = "([^"]+)"', manifest, re.M).group(1)
    out.mkdir(parents=True, exist_ok=True)
    target = out / f"meshtex-blender-{version}.zip"
    files = sorted(p for p in ADDON.iterdir() if p.is_file() and p.suffix in (".py", ".toml"))
    with zipfile.ZipFile(target, "w", zipfile.ZIP_DEFLATED) as z:
        for path in files:
            info = zipfile.ZipInfo(path.name, date_time=(2026, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            z.writestr(info, path.read_bytes())
    return target


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("dist"))
    print(build(ap.parse_args().out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
