"""Import jax with float64 enabled.

Every module of spintrack that needs jax imports it from here::

    from spintrack.models.jaxconfig import jax, jnp

so that ``jax_enable_x64`` is set before the first jax array is made.

Compiled kernels are also kept in jax's persistent compilation cache under
:func:`spintrack.models.paths.cache_dir` (``jax/``), so a fresh process (a CLI run, a
test's subprocess) does not compile the sensor models again: a cold
``spintrack simulate explorer11`` falls from ~37 s to ~10 s on a loaded
2-core machine. ``SPINTRACK_JAX_CACHE=0`` turns it off. jax keys the cache
by its version and the exact computation, so a stale entry is never reused.
Kernels that compile in less than ``SPINTRACK_JAX_CACHE_MIN_COMPILE_S`` seconds
(default 0.2) are not kept; the test suite sets 0, so its parallel workers and
the CLI subprocesses of its tests share every kernel one of them compiled.

CPU kernels are dispatched synchronously (``jax_cpu_enable_async_dispatch`` off; see below).
"""
import os

import jax

jax.config.update("jax_enable_x64", True)

# spintrack calls many small compiled kernels from Python loops (a Kalman recursion per data set, a sensor
# model per iteration) and converts each result at once: dispatching them on the calling thread saves the
# hand-over to jax's worker thread, ~40 us a call on a 2-core machine (SPINTRACK_JAX_ASYNC=1 restores it)
if os.environ.get("SPINTRACK_JAX_ASYNC", "0") != "1":
    try:
        jax.config.update("jax_cpu_enable_async_dispatch", False)
    except (AttributeError, KeyError):  # pragma: no cover - a jax without the option
        pass

if os.environ.get("SPINTRACK_JAX_CACHE", "1") != "0":
    try:
        from spintrack.models.paths import cache_dir

        jax.config.update("jax_compilation_cache_dir", str(cache_dir() / "jax"))
        jax.config.update("jax_persistent_cache_min_compile_time_secs",
                          float(os.environ.get("SPINTRACK_JAX_CACHE_MIN_COMPILE_S", "0.2")))
    except Exception:  # pragma: no cover - an unwritable home: compile every time, as before
        pass

import jax.numpy as jnp  # noqa: E402  (must follow the config update)

__all__ = ["jax", "jnp"]
