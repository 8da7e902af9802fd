"""Array views that numba does not reference-count, for the compiled loops (valve_actuator, engine.gas_kernel).

Why: numba increfs every array argument when a kernel is entered and decrefs it on the way out, and its
pruning of those pairs gives up in any kernel that calls another (the callee's error return is a path
without the decref). The fast solver's step helpers take a dozen arrays each, so a moving 25 us step made
some 150 such calls: a third of a 6000 rpm valve cycle and half of a 1000 rpm one (perf on the compiled
loop with a perf map of numba's functions; with the counting compiled out, the same cycles ran 1.37x and
1.87x faster). A view without a meminfo turns each of them into a test of a null pointer.

A kernel that calls these must say so in its cache key: valve_actuator._jit hashes this file with its own
kernels; engine.gas_kernel's numba cache is keyed on its own file only, so an edit here must be followed by
one there (its ``BORROW_VERSION``).
"""

from __future__ import annotations

from numba import njit
from numba.core import cgutils, types
from numba.extending import intrinsic

VERSION = 1  # bump with any change to the code below (engine.gas_kernel repeats it, see above)


@intrinsic
def borrow(typingctx, arr):
    """A view of ``arr`` that numba does not reference-count: the same data, shape and strides, no meminfo.

    Only for arrays that outlive every use of the view: a kernel borrows its arguments (the caller holds
    them) and its own scratch, whose owners it keeps alive to its end (:func:`keep`). A view is never
    returned to Python (its parent, too, is dropped).
    """
    if not isinstance(arr, types.Array):
        return None

    def codegen(context, builder, sig, args):
        src = context.make_array(sig.args[0])(context, builder, value=args[0])
        out = context.make_array(sig.return_type)(context, builder)
        out.meminfo = cgutils.get_null_value(out.meminfo.type)
        out.parent = cgutils.get_null_value(out.parent.type)
        out.nitems, out.itemsize, out.data = src.nitems, src.itemsize, src.data
        out.shape, out.strides = src.shape, src.strides
        return out._getvalue()

    return arr(arr), codegen


@njit(cache=True, nogil=True)
def keep(*arrays):
    """Does nothing: called at a kernel's end with the owners of its borrowed scratch, so numba releases them
    only there (it frees a local array after its last use)."""
    return len(arrays)
