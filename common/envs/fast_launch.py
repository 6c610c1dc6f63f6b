"""``warp.launch`` for the CPU path without most of its Python cost per launch.

A soft-body step launches about 700 kernels. Warp 0.3.1's ``launch`` spends 45-120 us of Python on each:
it rebinds the kernel's entry points with ``eval`` every time (it waits for a CUDA entry point that a
CPU build never gets), builds a new ctypes class for every vector argument, and a new ``array_t`` for
every array argument. This launcher resolves the entry point once, keeps one by-value class per vector
type, reuses each array's ``array_t`` for as long as the array has the same memory and shape, and the
launch bounds of each size. The
kernel then gets the same argument bytes, so results do not change; anything else (CUDA, adjoints, a
recording tape) goes to Warp's own ``launch``. ``enabled = False`` sends everything there.
"""

from __future__ import annotations

import ctypes
import weakref

import numpy as np

MAX_CACHED_BOUNDS = 256


class PackedLaunch:
    """Stands in for ``warp.launch`` under the other CPU launch wrappers (``cpu_path``)."""

    def __init__(self, warp):
        self._warp = warp
        self._launch = warp.launch
        self.enabled = True
        self._arrays: dict[int, tuple[weakref.ref, int, tuple, ctypes.Structure]] = {}
        self._value_types: dict[type, type] = {}
        self._plans: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
        self._bounds: dict = {}  # launch dims seen (a few per task; the contact count varies): bounds

    def __call__(self, kernel, dim, inputs=(), outputs=(), adj_inputs=(), adj_outputs=(), device="cpu",
                 adjoint=False):
        if not self.enabled or device != "cpu" or adjoint or adj_inputs or adj_outputs or \
                self._warp.context.runtime.tape:
            return self._launch(kernel, dim, list(inputs), list(outputs), list(adj_inputs), list(adj_outputs),
                                device, adjoint)
        if kernel.forward_cpu is None:
            if not kernel.module.load(device):
                return None
            kernel.hook()
        bounds = self._bounds.get(dim)
        if bounds is None:
            if len(self._bounds) >= MAX_CACHED_BOUNDS:
                self._bounds.clear()
            bounds = self._bounds[dim] = self._warp.types.launch_bounds_t(dim)
        if bounds.size <= 0:
            return None
        arguments = [*inputs, *outputs]
        plan = self._plans.get(kernel)
        if plan is None:
            plan = [(self._packer(kind), name, kind) for name, kind in kernel.input_types]
            self._plans[kernel] = plan
        if len(arguments) != len(plan):
            raise RuntimeError(f"Error launching kernel '{kernel.key}', passed {len(arguments)} arguments "
                               f"but kernel requires {len(plan)}.")
        params = [bounds]
        for value, (pack, name, kind) in zip(arguments, plan, strict=True):
            params.append(pack(kernel, name, kind, value))
        kernel.forward_cpu(*params)
        return None

    def _packer(self, kind):
        """How a value for an argument of type ``kind`` becomes its ctypes value, as Warp packs it."""
        types = self._warp.types
        if isinstance(kind, types.array):
            return self._array_ctype
        if isinstance(kind, self._warp.codegen.Struct):
            return _struct_ctype
        if issubclass(kind, ctypes.Array):
            return self._vector
        return _scalar_ctype

    def _array_ctype(self, kernel, name: str, kind, value) -> ctypes.Structure:
        if value is None:
            return self._warp.types.array_t()
        known = self._arrays.get(id(value))
        if known is not None and known[0]() is value and known[1] == value.ptr and known[2] == value.shape:
            return known[3]
        if not isinstance(value, self._warp.types.array) or value.dtype != kind.dtype or \
                value.ndim != kind.ndim or value.device != "cpu":
            raise RuntimeError(f"Error launching kernel '{kernel.key}', argument '{name}' is not a CPU array "
                               f"of {kind.dtype} with {kind.ndim} dimension(s)")
        packed = value.__ctype__()
        reference = weakref.ref(value, self._forget(id(value)))
        self._arrays[id(value)] = (reference, value.ptr, value.shape, packed)
        return packed

    def _forget(self, key: int):
        arrays = self._arrays

        def forget(_reference):
            arrays.pop(key, None)

        return forget

    def _vector(self, kernel, name: str, kind, value):
        holder = self._value_types.get(kind)
        if holder is None:
            holder = type(f"ValueArg_{kind.__name__}", (ctypes.Structure,), {"_fields_": [("value", kind)]})
            self._value_types[kind] = holder
        flat = np.asarray(value).reshape(-1).tolist()
        if len(flat) != kind._length_:
            raise RuntimeError(f"Error launching kernel '{kernel.key}', parameter for argument '{name}' has "
                               f"length {len(flat)}, but expected {kind._length_}.")
        packed = holder()
        packed.value[:] = flat
        return packed


def _struct_ctype(kernel, name: str, kind, value):
    return value._c_struct_


def _scalar_ctype(kernel, name: str, kind, value):
    return kind._type_(value)
