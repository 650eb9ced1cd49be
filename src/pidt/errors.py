"""The base class of pidt's own errors: problems a user can fix (a corrupt
record, a missing input, a bad shard or checkpoint, a failed write), as
opposed to bugs.

`pidt.stage.stage_main` prints a PidtError as one line naming the stage and
what the message names (file, record, field), with exit status 1.

Every PidtError survives pickling, whatever its __init__ takes: the extract
stage raises them in worker processes, and concurrent.futures sends a
worker's exception back pickled.  Python's default reduction re-calls
``cls(*self.args)``, which breaks for any subclass whose __init__ takes other
arguments than the message (the pool then dies with BrokenProcessPool and
the real error is lost); `__reduce__` below rebuilds the exception without
calling __init__.
"""

from __future__ import annotations


class PidtError(Exception):
    """An error in the input or environment, reported as one line."""

    def __reduce__(self):
        return _rebuild, (type(self), self.args, self.__dict__)


def _rebuild(cls: type, args: tuple, state: dict) -> BaseException:
    exc = cls.__new__(cls, *args)  # BaseException.__new__ stores args; __init__ is skipped
    exc.args = args
    exc.__dict__.update(state)
    return exc
