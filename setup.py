"""Packaging beyond pyproject.toml: the top-level static/ and models/ folders become package data.

pyproject.toml's package discovery cannot map a folder outside app/ into the package, so the
package list and that mapping are given here (app.resources finds them at run time); everything
else is in pyproject.toml.
"""

from setuptools import find_namespace_packages, find_packages, setup

DATA_FOLDERS = ("static", "models")  # as app.resources.DATA_FOLDERS (setup.py cannot import app)

data_packages = {f"app.{name}": name for name in DATA_FOLDERS}
subpackages = [f"app.{name}.{p}" for name in DATA_FOLDERS for p in find_namespace_packages(where=name)]

setup(
    packages=[*find_packages(include=["app", "app.*"]), *data_packages, *subpackages],
    package_dir=data_packages,
    package_data={"app": ["py.typed", "specs/*.toml"], **{package: ["**/*"] for package in data_packages}},
)
