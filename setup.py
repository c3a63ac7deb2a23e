"""Build hook: compile the 1 kHz hot path with Cython (optional).

The modules below stay plain Python: the ``.py`` file is the source of truth and
runs as is. When Cython and a C compiler are present at install time, each is
also compiled to an extension module of the same name, typed by the ``.pxd``
file beside it (Cython's "augmenting .pxd": the types live there, the code in
the ``.py``). The results are the same floating-point operations in the same
order (tests/test_compiled.py checks a closed loop bit for bit against the pure
source); the compiled cycle is several times cheaper (docs/benchmarks.md).

No compiler, no Cython, or a compile error: the install goes on with pure Python
(``Extension(optional=True)``), and ``epneu-run`` says which one it runs.
``EPNEU_PURE_PYTHON=1`` runs the pure source even where the extensions exist;
an extension older than its source is never used (see epneu_rt/_build.py).
"""
import functools
import importlib.util
import json
import os

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext as _build_ext

HERE = os.path.dirname(os.path.abspath(__file__))

# The modules of the cycle: read (hal.sim, plant, sensors, the load actuator, the world and the link's delay) ->
# supervise -> estimate, control (estimators, kalman, controller, cascade, model, design, reference) ->
# loop bookkeeping (loop, metrics) -> record (the ring's producer); the arming prediction's
# nominal cycle (nominal).
HOT_MODULES = [
    "hal.base",
    "epneu_rt.sim.plant",
    "epneu_rt.sim.sensors",
    "epneu_rt.sim.world",
    "epneu_rt.sim.wrapper",
    "epneu_rt.sim.delay",
    "epneu_rt.sim.load",
    "hal.sim",
    "epneu_rt.runtime.supervisor",
    "epneu_rt.control.estimators",
    "epneu_rt.control.kalman",
    "epneu_rt.control.controller",
    "epneu_rt.control.cascade",
    "epneu_rt.control.shaping",
    "epneu_rt.control.model",
    "epneu_rt.control.design",
    "epneu_rt.control.reference",
    "epneu_rt.runtime.metrics",
    "epneu_rt.runtime.clocks",
    "epneu_rt.runtime.loop",
    "epneu_rt.nominal",
    "epneu_rt.record.producer",
]


def source_of(mod):
    return os.path.join(*mod.split(".")) + ".py"


@functools.lru_cache(maxsize=None)
def _load_build_module():
    """epneu_rt/_build.py by path (not the package: nothing else of it is needed here)."""
    spec = importlib.util.spec_from_file_location("_epneu_build", os.path.join(HERE, "epneu_rt", "_build.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def source_hash(mod):
    """The hash epneu_rt/_build.py checks at import: one definition, used on both sides."""
    return _load_build_module().source_hash(os.path.join(HERE, source_of(mod)))


class build_ext(_build_ext):
    """Records each extension that really built (or was up to date) in epneu_rt/_compiled.json.

    A module whose optional build failed is left out, so that an old extension
    file beside it is never taken for the current source."""

    def run(self):
        self._built = {}
        super().run()
        text = json.dumps(dict(sorted(self._built.items())), indent=1) + "\n"
        targets = [os.path.join(HERE, "epneu_rt")]
        if not self.inplace:
            targets.append(os.path.join(self.build_lib, "epneu_rt"))
        for d in targets:
            os.makedirs(d, exist_ok=True)
            with open(os.path.join(d, "_compiled.json"), "w", encoding="utf-8") as fh:
                fh.write(text)

    def build_extension(self, ext):
        super().build_extension(ext)     # raises on failure (setuptools then skips an optional one)
        self._built[ext.name] = source_hash(ext.name)


def extensions():
    if os.environ.get("EPNEU_NO_COMPILE"):
        return []
    try:
        from Cython.Build import cythonize
    except ImportError:
        return []
    exts = [Extension(mod, [source_of(mod)], optional=True) for mod in HOT_MODULES]
    try:
        # cpow: double ** double is C's pow(), the function Python's float ** calls (Cython's
        # default evaluates it in complex arithmetic, which differs in the last bits; every base
        # raised to a fraction here is >= 0: |e| in the differentiator, L > 0)
        return cythonize(exts, nthreads=os.cpu_count() or 1, quiet=True,
                         compiler_directives={"language_level": 3, "embedsignature": True, "cpow": True})
    except Exception as exc:  # a Cython error must not stop the install: pure Python runs
        print(f"epneu-rt: not compiling the hot path ({exc}); pure Python", flush=True)
        return []


setup(ext_modules=extensions(), cmdclass={"build_ext": build_ext},
      options={"build_ext": {"parallel": os.cpu_count() or 1}})
