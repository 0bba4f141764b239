"""The granmri dashboard (Panel): ``granmri serve``.

- :mod:`app.data` - served files, uploads, data sets (no Panel)
- :mod:`app.state` - the user's choices: parameters only (no Panel, no I/O)
- :mod:`app.store` - catalog, uploads, data sets, fits through the core (no Panel)
- :mod:`app.plotdata` - what each panel plots, in display units (no Panel)
- :mod:`app.export` - matplotlib PNG of the profiles (no Panel)
- :mod:`app.elements` - HoloViews elements of every panel
- :mod:`app.views` - Panel viewers (widgets from the state's parameters, DynamicMaps)
- :mod:`app.main` - :func:`app.main.create_app` and :func:`app.main.serve`

Importing this package imports nothing heavy; Panel loads with ``app.views``/``app.main``.
"""

__all__: list[str] = []
