"""Tests of the Blender add-on (blender/keydance_blender); a package so that its conftest.py does not
shadow tests/conftest.py, which other test modules import by name."""
