"""Every error phantomgen and templates define is a PhantomgenError (one base to catch)."""

import importlib
import inspect
import pkgutil

import phantomgen
import templates
from phantomgen.core.errors import PhantomgenError


def _modules():
    for pkg in (phantomgen, templates):
        yield pkg
        for info in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
            yield importlib.import_module(info.name)


def test_every_error_class_subclasses_the_base():
    found, stray = [], []
    for mod in _modules():
        for name, obj in vars(mod).items():
            if (
                inspect.isclass(obj)
                and issubclass(obj, Exception)
                and obj.__module__ == mod.__name__
                and not name.startswith("_")
            ):
                where = found if issubclass(obj, PhantomgenError) else stray
                where.append(f"{mod.__name__}.{name}")
    assert not stray, f"errors outside the PhantomgenError base: {stray}"
    assert len(found) >= 20, found


def test_base_is_a_value_error_and_caught_by_the_cli():
    from cli import main

    assert issubclass(PhantomgenError, ValueError)
    assert main(["validate", "/nonexistent/phantom"]) == 2
