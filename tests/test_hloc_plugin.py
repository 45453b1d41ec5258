"""Registration in hloc (module, ``BaseModel`` subclass, confs) against a minimal stand-in hloc package built here.

The stand-in reproduces hloc 1.5's ``utils/base_model.py`` (``BaseModel``, ``dynamic_load``) and
``matchers/__init__.py`` (hloc is not on PyPI, so the real package is not a test dependency).
"""

import importlib
import sys
import types
import warnings

import numpy as np
import pytest
import torch

BASE_MODEL = '''
import inspect
import sys
from abc import ABCMeta, abstractmethod
from copy import copy

from torch import nn


class BaseModel(nn.Module, metaclass=ABCMeta):
    default_conf = {}
    required_inputs = []

    def __init__(self, conf):
        super().__init__()
        self.conf = conf = {**self.default_conf, **conf}
        self.required_inputs = copy(self.required_inputs)
        self._init(conf)
        sys.stdout.flush()

    def forward(self, data):
        for key in self.required_inputs:
            assert key in data, "Missing key {} in data".format(key)
        return self._forward(data)

    @abstractmethod
    def _init(self, conf):
        raise NotImplementedError

    @abstractmethod
    def _forward(self, data):
        raise NotImplementedError


def dynamic_load(root, model):
    module_path = f"{root.__name__}.{model}"
    module = __import__(module_path, fromlist=[""])
    classes = inspect.getmembers(module, inspect.isclass)
    classes = [c for c in classes if c[1].__module__ == module_path]
    classes = [c for c in classes if issubclass(c[1], BaseModel)]
    assert len(classes) == 1, classes
    return classes[0][1]
'''

MATCHERS_INIT = '''
def get_matcher(matcher):
    mod = __import__(f"{__name__}.{matcher}", fromlist=[""])
    return getattr(mod, "Model")
'''

MATCH_DENSE = '''
confs = {"loftr": {"output": "matches-loftr", "model": {"name": "loftr", "weights": "outdoor"}},
         "vmatcher_aachen": {"output": "user-defined"}}
'''


@pytest.fixture
def hloc(tmp_path, monkeypatch):
    """A stand-in ``hloc`` on sys.path; all hloc modules and the finder are removed afterwards."""
    root = tmp_path / "standin"
    for rel, text in {"hloc/__init__.py": "import logging\nlogger = logging.getLogger('hloc')\n",
                      "hloc/utils/__init__.py": "", "hloc/utils/base_model.py": BASE_MODEL,
                      "hloc/matchers/__init__.py": MATCHERS_INIT, "hloc/match_dense.py": MATCH_DENSE}.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    monkeypatch.syspath_prepend(str(root))

    def purge():
        for name in [m for m in sys.modules if m == "hloc" or m.startswith("hloc.")]:
            del sys.modules[name]
        sys.modules.pop("vmatcher_hloc.hloc_plugin", None)
        from vmatcher_hloc import hloc_plugin  # noqa: F401  (only to uninstall its finder)
        hloc_plugin.uninstall_finder()
        sys.modules.pop("vmatcher_hloc.hloc_plugin", None)
    purge()
    importlib.invalidate_caches()
    yield root
    purge()


def test_import_before_hloc_registers_through_the_finder(hloc):
    import vmatcher_hloc.hloc_plugin as plugin
    assert "hloc" not in sys.modules  # the plugin does not import hloc by itself
    from hloc import matchers
    from hloc.utils.base_model import BaseModel, dynamic_load
    model_cls = dynamic_load(matchers, "vmatcher")
    assert issubclass(model_cls, BaseModel) and model_cls.__module__ == "hloc.matchers.vmatcher"
    assert sys.modules["hloc.matchers.vmatcher"].VMatcher is model_cls
    assert matchers.vmatcher is sys.modules["hloc.matchers.vmatcher"]
    assert plugin.confs["vmatcher_aachen"]["model"]["name"] == "vmatcher"
    with pytest.raises(AttributeError):
        matchers.get_matcher("vmatcher")  # legacy API: no `Model` alias by design
    from hloc import match_dense  # imported after the plugin: the confs are there too, a user's one kept
    assert match_dense.confs["vmatcher_inloc"] == plugin.confs["vmatcher_inloc"]
    assert match_dense.confs["vmatcher_aachen"] == {"output": "user-defined"}
    assert match_dense.confs["loftr"]["model"]["name"] == "loftr"


def test_import_after_hloc_registers_and_adds_confs(hloc):
    import hloc.match_dense
    import hloc.matchers
    import vmatcher_hloc.hloc_plugin as plugin
    from hloc.utils.base_model import dynamic_load
    assert "hloc.matchers.vmatcher" in sys.modules
    assert dynamic_load(hloc.matchers, "vmatcher") is sys.modules["hloc.matchers.vmatcher"].VMatcher
    assert hloc.match_dense.confs["vmatcher_inloc"] == plugin.confs["vmatcher_inloc"]
    assert hloc.match_dense.confs["vmatcher_aachen"] == {"output": "user-defined"}  # setdefault: never replaced
    assert plugin.register() is plugin.register()  # idempotent


def test_standin_reproduces_hlocs_failure_modes(hloc):
    """hloc's rules: a foreign __module__ or an alias trips dynamic_load's assert (what register avoids)."""
    import hloc.matchers
    from hloc.utils.base_model import BaseModel, dynamic_load

    class Foreign(BaseModel):
        def _init(self, conf):
            pass

        def _forward(self, data):
            return data
    mod = types.ModuleType("hloc.matchers.foreign")
    mod.Foreign = Foreign
    sys.modules["hloc.matchers.foreign"] = mod
    with pytest.raises(AssertionError):
        dynamic_load(hloc.matchers, "foreign")  # __module__ mismatch -> []
    Foreign.__module__ = "hloc.matchers.foreign"
    assert dynamic_load(hloc.matchers, "foreign") is Foreign
    mod.Model = Foreign
    with pytest.raises(AssertionError):
        dynamic_load(hloc.matchers, "foreign")  # two entries (alias)


def test_hloc_style_call_with_the_real_model(hloc):
    """What hloc's match_dense does: Model(conf['model']).eval().to(device); model({'image0', 'image1'})."""
    import hloc.matchers
    import vmatcher_hloc.hloc_plugin as plugin
    from hloc.utils.base_model import dynamic_load
    conf = plugin.confs["vmatcher_aachen-t"]
    model_cls = dynamic_load(hloc.matchers, conf["model"]["name"])
    model = model_cls({**conf["model"], "weights": "random", "match_threshold": 0.0}).eval().to("cpu")
    assert model.conf["name"] == "vmatcher" and model.conf["variant"] == "T" and model.conf["opt"] is False
    rng = np.random.default_rng(0)
    import cv2
    im0 = torch.from_numpy(cv2.GaussianBlur(rng.uniform(0, 1, (72, 96)), (0, 0), 1.5).astype(np.float32))[None, None]
    pred = model({"image0": im0, "image1": torch.roll(im0, 2, -2)})
    k0, k1, s = pred["keypoints0"], pred["keypoints1"], pred["scores"]
    assert isinstance(k0, torch.Tensor) and k0.ndim == 2 and k0.shape == k1.shape and s.shape == (len(k0),)
    assert k0.dtype == torch.float32 and len(s) > 0
    assert torch.all(torch.remainder(k1, 1.0) == 0.5) and not torch.all(torch.remainder(k0, 1.0) == 0.5)
    with pytest.raises(AssertionError, match="Missing key image1 in data"):
        model({"image0": im0})
