"""Build-time switches of the engine.

PARALLEL: compile the per-pair and per-particle kernels with Numba's
parallel backend. Off by default: on this shared 2-core machine the thread
pool's launch latency (tens of microseconds per kernel, far more when the
cores are busy) costs more than it gains at a few thousand spheres, and
calibration runs one simulation per process anyway. Set the environment
variable CALIB_DEM_PARALLEL=1 before the first import to switch it on.
Results do not depend on it: forces are gathered per particle in a fixed
order either way.
"""

import os

PARALLEL = os.environ.get("CALIB_DEM_PARALLEL", "0") == "1"

# Numba's on-disk cache links callees into each caller's cached code, so a
# cached step loop would keep the kernels of the other setting; the parallel
# build is therefore never cached.
CACHE = not PARALLEL


def source_digest() -> str:
    """Hash of the engine's sources: keys caches that must not outlive a code change."""
    import hashlib
    from pathlib import Path

    here = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for name in ("config.py", "contact.py", "walls.py", "integrate.py", "neighbours.py", "engine.py", "sample.py", "shearbox.py"):
        try:
            h.update((here / name).read_bytes())
        except OSError:
            pass
    return h.hexdigest()


SOURCE_DIGEST = source_digest()


def _drop_stale_cache() -> None:
    """Delete Numba's cached kernels when any kernel source changed.

    Numba checks only the timestamp of the file that defines a cached
    function, but a cached caller embeds its callees: after an edit of
    ``contact.py`` the cached step loop of ``engine.py`` would keep the old
    law. The sources are hashed and the cache is cleared when they differ.
    """
    import hashlib
    from pathlib import Path

    here = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for name in ("config.py", "contact.py", "walls.py", "integrate.py", "neighbours.py", "engine.py", "sample.py"):
        try:
            h.update((here / name).read_bytes())
        except OSError:
            pass
    digest = h.hexdigest()
    cache = here / "__pycache__"
    stamp = cache / "calib_dem_sources.sha256"
    try:
        if stamp.exists() and stamp.read_text() == digest:
            return
        if cache.exists():
            for f in list(cache.glob("*.nbi")) + list(cache.glob("*.nbc")):
                try:
                    f.unlink()
                except OSError:
                    pass
        cache.mkdir(exist_ok=True)
        tmp = cache / f"{stamp.name}.{os.getpid()}"
        tmp.write_text(digest)
        tmp.replace(stamp)
    except OSError:
        pass  # a read-only install: nothing to clear


if CACHE:
    _drop_stale_cache()
