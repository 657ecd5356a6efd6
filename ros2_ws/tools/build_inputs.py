"""Print the files (path and content hash) whose change needs a new colcon build.

Python modules inside ament_python packages are symlinked by --symlink-install, so editing
them needs no rebuild; everything else (package.xml, CMakeLists, msg, setup.*, launch,
config, resource) does; so do the committed models, which slip_bringup installs into its share.
"""

import hashlib
import os
import sys


def main(src: str) -> None:
    """Write one line per build input to stdout, sorted."""
    rows = []
    for dirpath, dirnames, filenames in os.walk(src):
        dirnames[:] = sorted(d for d in dirnames if d not in ("__pycache__", ".pytest_cache"))
        rel = os.path.relpath(dirpath, src).split(os.sep)
        # src/<pkg>/<pkg>/... is the Python module dir: linked, not copied
        if len(rel) >= 2 and rel[0] == rel[1]:
            continue
        for f in sorted(filenames):
            p = os.path.join(dirpath, f)
            with open(p, "rb") as fh:
                rows.append(f"{p} {hashlib.sha256(fh.read()).hexdigest()}")
    sys.stdout.write("\n".join(sorted(rows)) + "\n")


if __name__ == "__main__":
    for d in sys.argv[1:]:  # src, and models/ (installed into slip_bringup's share)
        main(d)
