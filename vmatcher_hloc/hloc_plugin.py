"""Drop-in VMatcher for unmodified hloc scripts: ``hloc.matchers.vmatcher`` + ``confs``.

Usage::

    import vmatcher_hloc.hloc_plugin as vm            # registers hloc.matchers.vmatcher
    from hloc import match_dense
    features, matches = match_dense.main(vm.confs["vmatcher_aachen"], pairs, images, outputs)

How it satisfies hloc's ``dynamic_load(matchers, "vmatcher")`` (which imports ``hloc.matchers.vmatcher`` and asserts
that it holds exactly one ``BaseModel`` subclass whose ``__module__`` is that module name):

* :func:`register` imports hloc, defines the subclass of hloc's own ``BaseModel`` with ``__module__`` set to
  ``hloc.matchers.vmatcher`` (no aliases), installs the module in ``sys.modules`` and as ``hloc.matchers.vmatcher``,
  and adds :data:`confs` to ``hloc.match_dense.confs`` (``setdefault``: a user's conf of the same name stays);
* importing this module calls :func:`register` when hloc is already imported, and otherwise installs a
  ``MetaPathFinder`` that creates the module the first time hloc imports it, and adds the confs when
  ``hloc.match_dense`` imports (hloc is not imported here).

The model follows hloc's LoFTR wrapper: ``image0``/``image1`` (1, C, H, W) in [0, 1] -> unbatched float32
``keypoints0`` (refined, sub-pixel), ``keypoints1`` (VMatcher's lattice side), ``scores``, in the pixels of the
given tensors. ``hloc.matchers.get_matcher("vmatcher")`` (legacy API, looks for ``Model``) is not supported:
adding a ``Model`` alias would make ``dynamic_load`` see two classes.
"""

from __future__ import annotations

import copy
import importlib.abc
import importlib.machinery
import sys
import types
from typing import Any

from .matching.confs import confs as _confs
from .matching.confs import DEFAULT_MODEL_CONF

MODULE = "hloc.matchers.vmatcher"

#: the VMatcher dense confs (hloc keys; ``model.name == "vmatcher"``), e.g. ``confs["vmatcher_aachen"]``
confs: dict[str, dict[str, Any]] = copy.deepcopy(_confs)


def _define_model(base_model: type, module_name: str) -> type:
    """The hloc matcher class, a subclass of hloc's ``BaseModel`` that belongs to ``module_name``."""
    from .matching.dense import VMatcherDense

    class VMatcher(base_model):
        default_conf = {k: v for k, v in DEFAULT_MODEL_CONF.items() if k != "name"}
        required_inputs = ["image0", "image1"]

        def _init(self, conf):
            self.net = VMatcherDense(conf)

        def _forward(self, data):
            return self.net(data)

    VMatcher.__module__ = module_name
    VMatcher.__qualname__ = "VMatcher"
    return VMatcher


def _fill(module: types.ModuleType) -> None:
    from hloc.utils.base_model import BaseModel

    module.VMatcher = _define_model(BaseModel, module.__name__)
    module.__vmatcher_hloc__ = True


def _merge_confs(hloc_confs: dict[str, dict[str, Any]]) -> None:
    """Add :data:`confs` to hloc's ``match_dense.confs``; a user's conf of the same name stays."""
    for name, conf in confs.items():
        hloc_confs.setdefault(name, copy.deepcopy(conf))


def _add_confs() -> None:
    try:
        import hloc.match_dense as hloc_match_dense
    except Exception:  # hloc.match_dense needs torchvision/kornia-free imports; optional
        return
    _merge_confs(hloc_match_dense.confs)


def register(add_confs: bool = True) -> type:
    """Make ``hloc.matchers.vmatcher`` importable now; returns the registered ``BaseModel`` subclass."""
    import hloc.matchers

    module = sys.modules.get(MODULE)
    if module is None or not getattr(module, "__vmatcher_hloc__", False):
        module = types.ModuleType(MODULE, __doc__.splitlines()[0])
        module.__file__ = __file__
        _fill(module)
        sys.modules[MODULE] = module
    setattr(hloc.matchers, "vmatcher", module)
    if add_confs:
        _add_confs()
    return module.VMatcher


class _Loader(importlib.abc.Loader):
    def create_module(self, spec):
        return None  # default module creation

    def exec_module(self, module):
        _fill(module)


class _ConfsLoader(importlib.abc.Loader):
    """hloc's own loader of ``hloc.match_dense``, then :func:`_merge_confs` once the module has run."""

    def __init__(self, loader: importlib.abc.Loader):
        self.loader = loader

    def create_module(self, spec):
        return self.loader.create_module(spec)

    def exec_module(self, module):
        self.loader.exec_module(module)
        _merge_confs(module.confs)


class VMatcherFinder(importlib.abc.MetaPathFinder):
    """Claims ``hloc.matchers.vmatcher`` (only if no real file provides it), and adds :data:`confs` to
    ``hloc.match_dense.confs`` when hloc imports it, without importing hloc beforehand."""

    def find_spec(self, fullname, path=None, target=None):
        if fullname == "hloc.match_dense":
            spec = importlib.machinery.PathFinder.find_spec(fullname, path)
            if spec is not None and spec.loader is not None and not isinstance(spec.loader, _ConfsLoader):
                spec.loader = _ConfsLoader(spec.loader)
            return spec
        if fullname != MODULE:
            return None
        return importlib.machinery.ModuleSpec(fullname, _Loader(), origin=__file__)


def install_finder() -> None:
    """Put the finder on ``sys.meta_path`` (idempotent): first, so that it sees ``hloc.match_dense`` before the
    path finder loads it; every other name it declines."""
    if not any(isinstance(f, VMatcherFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, VMatcherFinder())


def uninstall_finder() -> None:
    sys.meta_path[:] = [f for f in sys.meta_path if not isinstance(f, VMatcherFinder)]


install_finder()
if "hloc" in sys.modules:
    register()
