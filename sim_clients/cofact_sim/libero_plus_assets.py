"""Fetch LIBERO-plus's own scene assets (new objects, light and table scenes: what the light, background and
layout dimensions' `_add_` tasks need) from the hub into the user's cache, where libero_plus.prepare() points
the package: `python -m cofact_sim.libero_plus_assets`. huggingface_hub downloads the archive into its cache
(progress bar; a dropped connection resumes where it stopped); it is then unpacked beside LIBERO's base assets,
each file once, so an interrupted unpacking goes on where it stopped."""

from __future__ import annotations

import argparse
import sys
import zipfile
from pathlib import Path

REPO_ID = "Sylvest/LIBERO-plus"  # the dataset repository LIBERO-plus's README names for its assets
FILENAME = "assets.zip"


def fetched_dir() -> Path:
    """Where the unpacked release lives (its `assets/` folder)."""
    from cofact_sim.libero_plus import assets_dir

    return assets_dir().parent / "fetched"


def download(repo_id: str = REPO_ID, filename: str = FILENAME, revision: str | None = None) -> Path:
    from huggingface_hub import hf_hub_download

    return Path(hf_hub_download(repo_id, filename, repo_type="dataset", revision=revision))


def unpack(archive: Path, dest: Path) -> int:
    """Unpack the archive's assets/ tree into dest (files already there with their size are kept); returns the
    number of files written."""
    from tqdm import tqdm

    written = 0
    with zipfile.ZipFile(archive) as zf:
        members = [m for m in zf.infolist() if not m.is_dir() and "__MACOSX" not in m.filename]
        for m in tqdm(members, desc="unpacking", unit="file"):
            name = m.filename[m.filename.index("assets/"):] if "assets/" in m.filename else f"assets/{m.filename}"
            target = dest / name
            if target.is_file() and target.stat().st_size == m.file_size:
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            partial = target.with_name(target.name + ".part")
            with zf.open(m) as src, open(partial, "wb") as out:
                while chunk := src.read(1 << 20):
                    out.write(chunk)
            partial.replace(target)
            written += 1
    return written


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--repo-id", default=REPO_ID, help="hub dataset holding the archive")
    p.add_argument("--filename", default=FILENAME, help="the archive in it")
    p.add_argument("--revision", default=None, help="a branch, tag or commit (default: main)")
    args = p.parse_args(argv)
    from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError

    try:
        archive = download(args.repo_id, args.filename, args.revision)
    except (HfHubHTTPError, LocalEntryNotFoundError, OSError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"libero_plus_assets: cannot fetch {args.filename} from {args.repo_id}: {first}", file=sys.stderr)
        return 2
    dest = fetched_dir()
    n = unpack(archive, dest)
    from cofact_sim.libero_plus import relink_assets

    relink_assets()
    print(f"LIBERO-plus assets: {n} files unpacked into {dest / 'assets'} (archive kept in the hub cache: {archive})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
