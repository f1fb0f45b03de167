"""The packages of the wheel, found rather than listed (the metadata is in pyproject.toml).

Every package under rl4eng/, plus rl4eng.conf: the Hydra configs of the top-level conf/, mapped by
pyproject.toml's package-dir, which discovery under rl4eng/ cannot see.
"""

from setuptools import find_packages, setup

setup(packages=[*find_packages(include=["rl4eng", "rl4eng.*"]), "rl4eng.conf"])
