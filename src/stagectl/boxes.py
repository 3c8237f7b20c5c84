"""One-element boxes that a compiled function reads and writes in place.

Handing numba a NamedTuple of many fields costs a field's unboxing each, on every
call; a box costs a pointer. The boxes are numba's typed lists, made here and read and
written only by compiled (and cached) functions: a typed list used from
the interpreter compiles its own methods for each item type in every process, which
cost each new process that made a rig 2 s. Interpreted (``STAGECTL_NO_JIT=1``),
a box is a plain list.
"""

from __future__ import annotations

from typing import Any

from stagectl.jit import HAVE_NUMBA, JIT_DISABLED, compile_loop


def _plain_box(value: Any) -> Any:
    return [value]


if JIT_DISABLED or not HAVE_NUMBA:
    box = _plain_box
else:
    from numba.typed import List

    def _typed_box(value: Any) -> Any:
        b = List()
        b.append(value)
        return b

    box = compile_loop(_typed_box)
