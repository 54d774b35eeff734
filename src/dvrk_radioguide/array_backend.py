"""One tiny array backend for the code that runs on numpy and on torch alike.

The probe model, the counting noise, the CPS filter and the joint model are each written once
against ``array_ops(x)``: numpy for arrays and numbers, torch (on the first tensor's dtype and
device) for tensors. torch is never imported here: a tensor can only exist if its caller did.
"""
import sys

import numpy as np



class _NumpyOps:
    """The handful of array operations the probe and joint models need, on numpy."""

    name = "numpy"
    sqrt = staticmethod(np.sqrt)
    sin = staticmethod(np.sin)
    cos = staticmethod(np.cos)
    abs = staticmethod(np.abs)
    atan2 = staticmethod(np.arctan2)
    hypot = staticmethod(np.hypot)
    where = staticmethod(np.where)
    minimum = staticmethod(np.minimum)
    maximum = staticmethod(np.maximum)

    @staticmethod
    def asarray(x, like=None):
        x = np.asarray(x)
        if x.dtype.kind != "f":
            target = np.asarray(like).dtype if like is not None else np.dtype(np.float64)
            x = x.astype(target if target.kind == "f" else np.float64)
        return x

    @staticmethod
    def clip(x, low, high):
        return np.clip(x, low, high)

    @staticmethod
    def sum(x, axis):
        return np.sum(x, axis=axis)

    @staticmethod
    def cross(a, b):
        return np.cross(a, b)

    @staticmethod
    def zeros_like(x):
        return np.zeros_like(x)

    @staticmethod
    def all_finite(x):
        return bool(np.all(np.isfinite(x)))

    @staticmethod
    def any_true(x):
        return bool(np.any(x))

    @staticmethod
    def matches(x):
        return isinstance(x, np.ndarray)

    @staticmethod
    def like(values, ref):
        return np.asarray(values, dtype=ref.dtype)

    @staticmethod
    def is_float(x):
        return np.issubdtype(x.dtype, np.floating)

    @staticmethod
    def copy(x):
        return x.copy()

    @staticmethod
    def bool_zeros(shape, ref):
        return np.zeros(shape, dtype=bool)

    @staticmethod
    def stack_repeat(x, n):
        return np.repeat(x[None], n, axis=0)


class _TorchOps:
    """The same operations on torch tensors (dtype and device follow the first tensor input)."""

    name = "torch"

    def __init__(self, torch, like):
        self.torch = torch
        self.dtype = like.dtype if like.is_floating_point() else torch.get_default_dtype()
        self.device = like.device

    def asarray(self, x, like=None):
        return self.torch.as_tensor(x, dtype=self.dtype, device=self.device)

    def sqrt(self, x):
        return self.torch.sqrt(x)

    def sin(self, x):
        return self.torch.sin(x)

    def cos(self, x):
        return self.torch.cos(x)

    def abs(self, x):
        return self.torch.abs(x)

    def atan2(self, y, x):
        return self.torch.atan2(y, x)

    # Python numbers stay numbers (no host-to-device copy per call on CUDA).
    def hypot(self, x, y):
        if not self.torch.is_tensor(y):
            y = self.torch.full_like(x, y)
        return self.torch.hypot(x, y)

    def where(self, cond, a, b):
        if not self.torch.is_tensor(a) and not self.torch.is_tensor(b):
            a = self.torch.full_like(cond, a, dtype=self.dtype)
        return self.torch.where(cond, a, b)

    def minimum(self, a, b):
        if not self.torch.is_tensor(b):
            return self.torch.clamp(a, max=b)
        return self.torch.minimum(self.asarray(a), b)

    def maximum(self, a, b):
        if not self.torch.is_tensor(b):
            return self.torch.clamp(a, min=b)
        return self.torch.maximum(self.asarray(a), b)

    def clip(self, x, low, high):
        if self.torch.is_tensor(low) or self.torch.is_tensor(high):  # tensor bounds (old torch's clamp
            return self.torch.minimum(self.torch.maximum(x, self.asarray(low)), self.asarray(high))  # takes numbers)
        return self.torch.clamp(x, low, high)

    def sum(self, x, axis):
        return self.torch.sum(x, dim=axis)

    def cross(self, a, b):
        a, b = self.torch.broadcast_tensors(a, b)
        return self.torch.linalg.cross(a, b, dim=-1)

    def zeros_like(self, x):
        return self.torch.zeros_like(x)

    def all_finite(self, x):
        return bool(self.torch.isfinite(x).all())

    def any_true(self, x):
        return bool(self.torch.as_tensor(x).any())

    def matches(self, x):
        return self.torch.is_tensor(x)

    def like(self, values, ref):
        return self.torch.as_tensor(values, dtype=ref.dtype, device=ref.device)

    def is_float(self, x):
        return x.is_floating_point()

    def copy(self, x):
        return x.clone()

    def bool_zeros(self, shape, ref):
        return self.torch.zeros(shape, dtype=self.torch.bool, device=ref.device)

    def stack_repeat(self, x, n):
        return x.unsqueeze(0).repeat((n,) + (1,) * x.dim())


_NUMPY_OPS = _NumpyOps()


def is_torch(x):
    """True for a torch tensor (without importing torch when nobody else has)."""
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def array_ops(*xs):
    """The backend for these inputs: torch if any is a tensor (on its dtype/device), else numpy."""
    for x in xs:
        if is_torch(x):
            return _TorchOps(sys.modules["torch"], x)
    return _NUMPY_OPS


def strict_array_ops(x):
    """``array_ops`` for a numpy array or a torch tensor; TypeError for anything else."""
    if is_torch(x) or isinstance(x, np.ndarray):
        return array_ops(x)
    raise TypeError("expected a numpy array or a torch tensor, got %s" % type(x).__name__)
