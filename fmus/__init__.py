"""pythonfmu slave scripts of the masfdi FMUs (one script and class per FMU kind).

Nothing imports them from here: ``build_fmus.builder`` finds this folder next to its own
package and copies the scripts into each FMU's ``resources/`` together with
``masfdi/runtime.py`` (as ``masfdi_runtime.py``) and the FMU's JSON data. (Looking the
folder up by path, not by importing ``fmus``, keeps a user's own folder named ``fmus`` in
the working directory from shadowing it.)
"""
