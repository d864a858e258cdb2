"""The package's top level: every lazy export is the object its module defines, and importing
the package (or the recorder) does not import torch."""

import importlib
import importlib.metadata
import subprocess
import sys

import pytest

import torchmap

NAMES = {"Grid", "RobotSamples", "forward_backward", "OUKernel", "fit_map", "DynamicMap", "smooth_loop",
         "loop_log_odds", "BeamModel", "load_config"}


def test_every_lazy_export_is_its_modules_object():
    assert set(torchmap.__all__) == NAMES and torchmap.__all__ == sorted(torchmap.__all__)
    for name in torchmap.__all__:
        module = importlib.import_module(torchmap._EXPORTS[name])
        obj = getattr(torchmap, name)
        assert obj is getattr(module, name), name
        assert obj.__module__ == module.__name__, name  # defined there, not re-exported from elsewhere
        assert name in module.__all__, name
    namespace: dict = {}
    exec("from torchmap import *", namespace)
    assert NAMES <= set(namespace) and namespace["fit_map"] is torchmap.fit_map
    with pytest.raises(AttributeError, match="has no attribute 'no_such_name'"):
        torchmap.no_such_name  # noqa: B018
    assert torchmap.__version__ == importlib.metadata.version("torchmap")


def test_importing_the_package_and_the_recorder_does_not_import_torch():
    code = ("import sys, torchmap, torchmap.record; "
            "bad = sorted(m for m in ('torch', 'matplotlib') if m in sys.modules); "
            "sys.exit('imported: ' + ', '.join(bad) if bad else 0)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
