"""Point the ROS 2 wheels' exported CMake files at this machine's Python and NumPy headers.

The message packages on PyPI were built in a manylinux container; their exported
CMake targets name that container's include folders, so CMake refuses to build
any interface package against them ("includes non-existent path"). This script
rewrites those two folders, in every ``*.cmake`` under ``<prefix>/share``, to the
ones of the running interpreter. It is idempotent: a second run changes nothing.

Usage: python scripts/fix_ros_cmake_paths.py [PREFIX]   (default: sys.prefix)
"""

import pathlib
import sys
import sysconfig

import numpy

BUILD_MACHINE_PATHS = {
    "/opt/python/cp311-cp311/include/python3.11": sysconfig.get_paths()["include"],
    "/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include": numpy.get_include(),
}


def fix_cmake_files(prefix: pathlib.Path) -> int:
    """Rewrite the build machine's include folders under ``prefix/share``; return how many files changed."""
    changed = 0
    for cmake_file in (prefix / "share").rglob("*.cmake"):
        text = cmake_file.read_text()
        fixed = text
        for wrong, right in BUILD_MACHINE_PATHS.items():
            fixed = fixed.replace(wrong, right)
        if fixed != text:
            cmake_file.write_text(fixed)
            changed += 1
    return changed


def main() -> int:
    prefix = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else sys.prefix)
    if not (prefix / "share").is_dir():
        print(f"error: {prefix}/share does not exist; is {prefix} a venv with the ROS 2 wheels?", file=sys.stderr)
        return 1
    for path in BUILD_MACHINE_PATHS.values():
        if not pathlib.Path(path).is_dir():
            print(f"error: {path} does not exist; install the Python headers (python3-dev) and numpy", file=sys.stderr)
            return 1
    print(f"fixed include paths in {fix_cmake_files(prefix)} CMake files under {prefix}/share")
    return 0


if __name__ == "__main__":
    sys.exit(main())
