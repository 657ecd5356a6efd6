"""Rewrite the build-machine paths baked into the ROS 2 wheels' CMake exports (idempotent).

The wheels' ``share/*/cmake/*.cmake`` point at ``/opt/python/cp311-cp311/include/python3.11``
and that interpreter's numpy include dir; colcon then fails with "includes non-existent path".
"""

import glob
import os
import sys
import sysconfig

import numpy

BAKED = {
    "/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include": numpy.get_include(),
    "/opt/python/cp311-cp311/include/python3.11": sysconfig.get_paths()["include"],
}


def main(prefix: str) -> int:
    """Rewrite every CMake file under prefix/share; return the number of files changed."""
    changed = 0
    for path in glob.glob(os.path.join(prefix, "share", "*", "cmake", "*.cmake")):
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
        new = text
        for old, repl in BAKED.items():  # numpy first: it contains the other as a prefix
            new = new.replace(old, repl)
        if new != text:
            with open(path, "w", encoding="utf-8") as fh:
                fh.write(new)
            changed += 1
    print(f"rewrote {changed} CMake files")
    return changed


if __name__ == "__main__":
    main(sys.argv[1])
