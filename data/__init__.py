"""The bundled data, installed as ``spintrack.data``: scenarios, sensor configurations, star names
and the transcribed tables. Code reads them through :func:`spintrack.models.paths.data_dir`.

This file only makes the folder a regular package: setuptools' editable install cannot import a
folder without one below a regular package, and :func:`importlib.resources.files` gives a real
directory (not a ``MultiplexedPath``) only for a regular package.
"""
