"""Build the optional compiled extensions: the event search (hasta_ctrl/sim/_march.c) and the
``hasta_ipc`` hub's relay loop (firmware_bridge/sim/_hubrelay.c).

Everything else is configured in pyproject.toml. Without a C compiler the build of an
extension is skipped with a warning and hasta-ctrl uses the Python implementation of the same
algorithm (hasta_ctrl.sim.events; the hub's Python relay thread), which gives the same results,
only slower.
"""

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext


class OptionalBuildExt(build_ext):
    def run(self):
        try:
            super().run()
        except Exception as exc:  # noqa: BLE001 - any compiler failure
            print(f"WARNING: compiled event search not built ({exc}); using the NumPy version")

    def build_extension(self, ext):
        try:
            super().build_extension(ext)
        except Exception as exc:  # noqa: BLE001
            print(f"WARNING: {ext.name} not built ({exc}); using the Python version")


setup(
    ext_modules=[
        Extension(
            "hasta_ctrl.sim._march",
            ["hasta_ctrl/sim/_march.c"],
            extra_compile_args=[
                "-O3",
                "-std=c99",
                "-fno-fast-math",
                "-fcx-fortran-rules",
                "-fno-math-errno",
            ],
        ),
        Extension(
            "firmware_bridge.sim._hubrelay",
            ["firmware_bridge/sim/_hubrelay.c"],
            extra_compile_args=["-O2", "-std=gnu99"],
        ),
    ],
    cmdclass={"build_ext": OptionalBuildExt},
)
