"""Every module of twipjax has a docstring, and so does every public function, class and method.

Public means: a name not starting with ``_`` in the module's namespace (only the names in
``__all__`` where a module defines one) whose object was defined in that module
(``obj.__module__ == module.__name__``; re-exports are checked where they are defined), and, for
each such class, the non-underscore functions, properties, static and class methods in the
class's own ``__dict__`` (inherited ones such as a NamedTuple's ``count``/``index`` are not its
author's). A NamedTuple's or dataclass's auto-generated docstring (``"Name(a, b)"``,
``"Name(a: float, b: int)"``) counts as missing. Functions behind ``functools.lru_cache`` or
``jax.jit`` are checked through ``__wrapped__``. Nothing is compiled: the test only imports.
"""

import dataclasses
import importlib
import inspect
import pkgutil
import types

import twipjax


def _missing(doc) -> bool:
    return not isinstance(doc, str) or not doc.strip()


def _auto_class_doc(cls) -> str | None:
    """The docstring Python would have generated for ``cls`` (NamedTuple/dataclass), else None."""
    fields = getattr(cls, "_fields", None)
    if isinstance(fields, tuple) and issubclass(cls, tuple):
        return f"{cls.__name__}({', '.join(fields)})"
    if dataclasses.is_dataclass(cls):
        try:
            return cls.__name__ + str(inspect.signature(cls)).replace(" -> None", "")
        except (TypeError, ValueError):
            return None
    return None


def _class_doc_missing(cls) -> bool:
    doc = cls.__dict__.get("__doc__")
    return _missing(doc) or doc == _auto_class_doc(cls)


def _as_function(obj):
    """``obj`` as a plain function (unwrapping lru_cache/jit/functools.wraps), or None."""
    try:
        inner = inspect.unwrap(obj)
    except ValueError:  # a __wrapped__ cycle
        return None
    return inner if inspect.isfunction(inner) else None


def _method_doc(attr):
    """(is a method, its docstring) for one entry of a class ``__dict__``."""
    if isinstance(attr, property):
        return True, attr.__doc__ if attr.__doc__ is not None else getattr(attr.fget, "__doc__", None)
    if isinstance(attr, (staticmethod, classmethod)):
        attr = attr.__func__
    fn = _as_function(attr)
    if fn is None:
        return False, None
    return True, fn.__doc__


def undocumented(module: types.ModuleType) -> list[str]:
    """The offenders of one module as ``module.qualname`` (the bare module name: no module docstring)."""
    name = module.__name__
    out = []
    if _missing(module.__doc__):
        out.append(name)
    public = getattr(module, "__all__", None)
    if public is None:
        public = [n for n in vars(module) if not n.startswith("_")]
    for attr_name in public:
        obj = getattr(module, attr_name, None)
        if getattr(obj, "__module__", None) != name:
            continue
        if inspect.isclass(obj):
            if _class_doc_missing(obj):
                out.append(f"{name}.{obj.__qualname__}")
            for meth_name, attr in obj.__dict__.items():
                if meth_name.startswith("_"):
                    continue
                is_method, doc = _method_doc(attr)
                if is_method and _missing(doc):
                    out.append(f"{name}.{obj.__qualname__}.{meth_name}")
        else:
            fn = _as_function(obj)
            if fn is not None and _missing(fn.__doc__):
                out.append(f"{name}.{getattr(fn, '__qualname__', attr_name)}")
    return out


def _all_modules():
    yield twipjax
    for info in pkgutil.walk_packages(twipjax.__path__, prefix="twipjax."):
        yield importlib.import_module(info.name)


def test_every_public_function_class_and_method_has_a_docstring():
    modules = list(_all_modules())
    assert len(modules) > 20  # the walk found the package (one import error would raise above)
    offenders = [o for m in modules for o in undocumented(m)]
    assert not offenders, f"{len(offenders)} without a docstring:\n" + "\n".join(offenders)


_PLANTED = '''
import functools
import os
from dataclasses import dataclass
from typing import NamedTuple

from os.path import join  # imported: not this module's


def foreign():  # stands for a re-export of an undocumented function defined elsewhere
    pass


foreign.__module__ = "elsewhere"


class Foreign:
    __module__ = "elsewhere"

    def method(self):
        pass


def documented():
    """Has one."""


def bare():
    pass


def blank():
    """   """


def _private():
    pass


@functools.lru_cache(maxsize=2)
def cached_bare(x):
    return x


class AutoTuple(NamedTuple):
    a: float
    b: int


class GoodTuple(NamedTuple):
    """Written by its author."""

    a: float

    def method_bare(self):
        return self.a


class Bare:
    pass


@dataclass
class AutoData:
    x: float


class Methods:
    """Documented class."""

    def fine(self):
        """Documented."""

    def plain(self):
        pass

    @property
    def prop(self):
        return 1

    @staticmethod
    def stat():
        pass

    @classmethod
    def klass(cls):
        pass

    def _hidden(self):
        pass

    def __repr__(self):
        return "Methods()"

    CONSTANT = 3
'''

_PLANTED_OFFENDERS = {
    "planted", "planted.bare", "planted.blank", "planted.cached_bare", "planted.AutoTuple",
    "planted.GoodTuple.method_bare", "planted.Bare", "planted.AutoData", "planted.Methods.plain",
    "planted.Methods.prop", "planted.Methods.stat", "planted.Methods.klass",
}


def _planted_module(name="planted", doc=None):
    module = types.ModuleType(name, doc)
    exec(compile(_PLANTED, f"<{name}>", "exec"), module.__dict__)
    return module


def test_the_collector_finds_planted_offenders():
    # exactly the planted ones: not the private, dunder, imported, inherited (NamedTuple count/index,
    # _replace) or documented ones, nor the class attribute
    assert set(undocumented(_planted_module())) == _PLANTED_OFFENDERS
    assert len(undocumented(_planted_module())) == len(_PLANTED_OFFENDERS)  # each once
    # a module docstring clears the module itself
    documented = _planted_module(doc="A module docstring.")
    assert set(undocumented(documented)) == _PLANTED_OFFENDERS - {"planted"}
    # __all__ narrows the public names: only those listed are checked
    documented.__all__ = ["documented", "bare", "Methods"]
    assert set(undocumented(documented)) == {
        "planted.bare", "planted.Methods.plain", "planted.Methods.prop", "planted.Methods.stat",
        "planted.Methods.klass"}
    # giving the offenders docstrings clears them
    for fn in (documented.bare, documented.Methods.plain, documented.Methods.stat,
               documented.Methods.klass.__func__):
        fn.__doc__ = "Now documented."
    documented.Methods.prop = property(documented.Methods.prop.fget, doc="Now documented.")
    assert undocumented(documented) == []
