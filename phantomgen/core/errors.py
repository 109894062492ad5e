"""The one error base of phantomgen.

Every module's error subclasses :class:`PhantomgenError`, so a caller (the CLI, a population
runner) can tell a named problem with the input from a bug: the first is reported in one line,
the second keeps its traceback. It is a :class:`ValueError` because every such error is a value
the caller passed (an option, a file, a mesh) that the stage cannot use.
"""

from __future__ import annotations


class PhantomgenError(ValueError):
    """A named problem with an input or a requested setting; the message says how to fix it."""
