"""pythonfmu slave scripts of the masfdi FMUs (one script and class per FMU kind).

They are package data, not modules to import: ``masfdi.build_fmus.builder`` reads them through
``importlib.resources`` and copies each into its FMU's ``resources/`` with ``masfdi_slave.py``
(the base class), ``masfdi/runtime.py`` (as ``masfdi_runtime.py``) and the FMU's JSON data,
where the FMU's Python host imports them by those top-level names.
"""
