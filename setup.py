"""Only what pyproject.toml cannot say: travlab-compat.pth goes to the top of site-packages,
so that the deprecated top-level names keep working (src/travlab/_hook.py)."""

import os

from setuptools import setup
from setuptools.command.build_py import build_py


class BuildPyWithPth(build_py):
    def run(self):
        super().run()
        self.copy_file(os.path.join("src", "travlab-compat.pth"), os.path.join(self.build_lib, "travlab-compat.pth"))

    def get_outputs(self, include_bytecode=True):
        return super().get_outputs(include_bytecode) + [os.path.join(self.build_lib, "travlab-compat.pth")]


setup(cmdclass={"build_py": BuildPyWithPth})
