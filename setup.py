"""Packaging layout: each top-level code folder is a subpackage of ``errloop``.

Subpackages inside those folders are discovered, not listed: a new domain folder with an
``__init__.py`` is in the wheel without touching this file.
"""

from setuptools import find_packages, setup

#: The top-level folders that are ``errloop.<folder>``; ``errloop/`` itself holds the rest.
FOLDERS = ("cli", "core", "devices", "firmware", "protocol", "sims", "ui")

packages = ["errloop", *(f"errloop.{p}" for p in find_packages("errloop"))]
for folder in FOLDERS:
    packages += [f"errloop.{folder}", *(f"errloop.{folder}.{p}" for p in find_packages(folder))]

setup(
    packages=packages,
    package_dir={"errloop": "errloop", **{f"errloop.{f}": f for f in FOLDERS}},
)
