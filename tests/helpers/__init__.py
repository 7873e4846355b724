"""Helpers shared by the tests, imported as ``tests.helpers.<module>``.

``tests`` is a package tree (an ``__init__.py`` in every folder), so pytest's default import
mode puts the repository root on the import path and names each test module by its full
dotted path: no test module imports another, and no test edits the import path.
"""
