"""pythonfmu slave scripts of the masfdi FMUs (one script and class per FMU kind).

The scripts are not imported from here: ``build_fmus.builder`` copies them into each FMU's
``resources/`` together with ``masfdi/runtime.py`` (as ``masfdi_runtime.py``) and the FMU's JSON data.
"""
from pathlib import Path

FMU_DIR = Path(__file__).resolve().parent

# role -> (script file, class name, resource file read by the class)
SCRIPTS = {
    "stimulus": ("masfdi_stimulus.py", "MasfdiStimulus", "stimulus.json"),
    "plant": ("masfdi_plant.py", "MasfdiPlant", "plant.json"),
    "observer": ("masfdi_observer.py", "MasfdiObserver", "observer.json"),
}
ROLES = tuple(SCRIPTS)
