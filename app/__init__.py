"""The granmri dashboard (Panel): ``granmri serve``.

This folder (``app/`` in the repository) installs as the package ``granmri_app``
(pyproject.toml ``package-dir``), so it never collides with another project's ``app``.

- :mod:`granmri_app.data` - served files, uploads, data sets (no Panel)
- :mod:`granmri_app.state` - the user's choices: parameters only (no Panel, no I/O)
- :mod:`granmri_app.store` - catalog, uploads, data sets, fits through the core (no Panel)
- :mod:`granmri_app.plotdata` - what each panel plots, trust marks, colours (no Panel)
- :mod:`granmri_app.export` - figure PNG/SVG, settings JSON, export names (no Panel)
- :mod:`granmri_app.elements` - HoloViews elements of every panel, the offline HTML figure
- :mod:`granmri_app.views` - Panel viewers (widgets from the state's parameters, DynamicMaps)
- :mod:`granmri_app.main` - :func:`~granmri_app.main.create_app` (the first page) and
  :func:`~granmri_app.main.serve`

Importing this package imports nothing heavy; Panel loads with ``views``/``main``.
"""

__all__: list[str] = []
