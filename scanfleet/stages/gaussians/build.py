"""Build the compiled CPU rasterizer (native/tile_raster.cpp) into a shared library: `python -m scanfleet.stages.gaussians.build`.

Why plain C++ behind ctypes rather than a torch C++ extension (measured on the 2-core dev machine, see README):
the library includes no torch headers, so it compiles in a few seconds instead of about a minute, needs
neither ninja nor pip build isolation (which would pull a CUDA torch), and does not have to be rebuilt
when torch changes; the ctypes call costs microseconds against milliseconds of work per call.

The library is named after a hash of the source and the compiler flags, so a stale build is never
loaded: it goes into the package folder (native/) when that is writable, else ~/.cache/scanfleet/native/.
`make setup` runs this module; the renderer falls back to the PyTorch backend (with one warning) when
no library matches the source.
"""

from __future__ import annotations

import argparse
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from scanfleet.errors import NativeBuildError

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("native") / "tile_raster.cpp"
# -march=native: the library is built on the machine that runs it (install time); -O3 and OpenMP SIMD
# vectorise the per-pixel loops. No -ffast-math: on GCC 12 it links crtfastmath.o, which would switch the
# whole process (torch included) to flush-to-zero; the source uses its own vectorisable exp instead.
CXXFLAGS = ("-O3", "-march=native", "-fopenmp", "-fPIC", "-shared", "-std=c++17", "-fno-math-errno", "-fvisibility=hidden")
CACHE_DIR = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "scanfleet" / "native"


def cpu_features() -> str:
    """What -march=native compiles for: the CPU's feature flags (Linux), else the processor's name."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):  # x86, ARM
                return " ".join(sorted(line.split(":", 1)[1].split()))
    except OSError:
        pass
    return platform.processor()


def source_key() -> str:
    """12 hex digits naming the build: hash of the source, the flags, the machine architecture and the CPU's
    features (a library built on another CPU of a shared folder or cluster is never loaded: it could hold
    instructions this one lacks)."""
    digest = hashlib.sha256(SOURCE.read_bytes())
    digest.update(" ".join(CXXFLAGS).encode())
    digest.update(platform.machine().encode())
    digest.update(cpu_features().encode())
    return digest.hexdigest()[:12]


def library_name() -> str:
    """File name of the library for the current source."""
    return f"_tile_raster_{source_key()}.so"


def candidate_paths() -> list[Path]:
    """Where a built library is looked for, in order: the package folder, then the user cache."""
    return [SOURCE.parent / library_name(), CACHE_DIR / library_name()]


def find_library() -> Path | None:
    """The built library for the current source, or None."""
    return next((p for p in candidate_paths() if p.is_file()), None)


def compiler() -> str:
    """The C++ compiler to use ($CXX, else g++ or c++ on PATH); NativeBuildError when there is none."""
    for name in (os.environ.get("CXX"), "g++", "c++"):
        if name and shutil.which(name):
            return name
    raise NativeBuildError("no C++ compiler found: install Debian's g++ (apt-get install g++) or set CXX")


def build(force: bool = False) -> Path:
    """Compile the library (unless one for this source exists); returns its path."""
    existing = find_library()
    if existing is not None and not force:
        return existing
    cxx = compiler()
    for target_dir in (SOURCE.parent, CACHE_DIR):
        try:
            target_dir.mkdir(parents=True, exist_ok=True)
            if os.access(target_dir, os.W_OK):
                break
        except OSError:
            continue
    else:
        raise NativeBuildError(f"neither {SOURCE.parent} nor {CACHE_DIR} is writable; cannot place the library")
    target = target_dir / library_name()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(dir=target_dir) as tmp:
        out = Path(tmp) / target.name
        cmd = [cxx, *CXXFLAGS, str(SOURCE), "-o", str(out)]
        result = subprocess.run(cmd, capture_output=True, text=True)
        if result.returncode != 0:
            raise NativeBuildError(f"compiling {SOURCE.name} failed ({' '.join(cmd)}):\n{result.stderr[-4000:]}")
        os.replace(out, target)  # atomic: a concurrent loader never sees half a file
    for stale in target_dir.glob("_tile_raster_*.so"):
        if stale != target:
            stale.unlink(missing_ok=True)
    log.info("built %s in %.1f s", target, time.perf_counter() - t0)
    return target


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Build scanfleet's compiled CPU rasterizer")
    parser.add_argument("--force", action="store_true", help="rebuild even if a library for this source exists")
    parser.add_argument("--check", action="store_true", help="only say whether a library for this source exists")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.check:
        path = find_library()
        log.info("compiled rasterizer: %s", path if path else "not built (run python -m scanfleet.stages.gaussians.build)")
        return 0 if path else 1
    try:
        path = build(force=args.force)
    except NativeBuildError as exc:
        log.error("%s", exc)
        return 1
    log.info("compiled rasterizer ready: %s", path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
