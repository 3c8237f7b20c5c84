"""One-element boxes that a compiled function reads and writes in place.

Handing numba a NamedTuple of many fields costs a field's unboxing each, on every
call; a box costs a pointer. A box is made here and read and written only by
compiled (and cached) functions, as ``b[0]`` and ``b[0] = value``, the way a
one-element list is.

Compiled, a box is a numba StructRef of one field. It used to be numba's typed list,
whose unboxing calls back into Python on every call (to unpickle the List class it
checks the argument against), which cost the control loop's two boxed calls a tick
about 2 µs each after the loop's sleep; a StructRef's unboxing reads one attribute.
It is not type-checked on the way in: a compiled function is handed the box it was
compiled for (the rig's, the controller's). Interpreted (``STAGECTL_NO_JIT=1``), a
box is a plain list.
"""

from __future__ import annotations

from typing import Any

from stagectl.jit import HAVE_NUMBA, JIT_DISABLED, compile_loop


def _plain_box(value: Any) -> Any:
    return [value]


if JIT_DISABLED or not HAVE_NUMBA:
    box = _plain_box
else:
    import operator

    from numba.core import types
    from numba.experimental import structref
    from numba.extending import overload

    @structref.register
    class BoxType(types.StructRef):
        """The type of a box: one field, ``item``, of the boxed value's type."""

        def preprocess_fields(self, fields: Any) -> Any:
            return tuple((name, types.unliteral(t)) for name, t in fields)  # type: ignore[no-untyped-call]

    class Box(structref.StructRefProxy):
        """A box as Python holds it: a handle only compiled functions open."""

    structref.define_proxy(Box, BoxType, ["item"])  # type: ignore[no-untyped-call]

    @overload(operator.getitem)
    def _box_getitem(b: Any, index: Any) -> Any:
        if isinstance(b, BoxType):
            # numba holds the implementation's signature, annotations and all, to this one's
            def get(b: Any, index: Any) -> Any:
                return b.item

            return get
        return None

    @overload(operator.setitem)
    def _box_setitem(b: Any, index: Any, value: Any) -> Any:
        if isinstance(b, BoxType):

            def put(b: Any, index: Any, value: Any) -> None:
                b.item = value

            return put
        return None

    def _structref_box(value: Any) -> Any:
        return Box(value)  # type: ignore[no-untyped-call]

    box = compile_loop(_structref_box)
