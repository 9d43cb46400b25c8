"""Shared test fixtures. Benchmarks under tests/benchmarks are not tests."""
import os

collect_ignore = ["benchmarks"]

# Derived caches go to a per-run folder so tests never depend on a stale one.
os.environ.setdefault("SPINTRACK_CACHE", os.path.join(os.path.dirname(__file__), "..", "build", "test-cache"))
# every compiled kernel goes to that folder's jax cache (not only those over 0.2 s): the suite's workers and the
# spintrack subprocesses its tests start then compile each kernel once between them (models/jaxconfig.py)
os.environ.setdefault("SPINTRACK_JAX_CACHE_MIN_COMPILE_S", "0")
