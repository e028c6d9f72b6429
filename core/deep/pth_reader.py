"""Read a PyTorch ``state_dict`` file (``torch.save``) into numpy arrays without PyTorch.

A ``.pth`` file is a pickle whose tensors point at raw storages by "persistent id". Unpickling it
with the standard unpickler would let the file run arbitrary code, so this reader uses an
unpickler whose ``find_class`` knows only the handful of names a plain state_dict refers to
(``OrderedDict``, the tensor-rebuild helpers, the storage types) and maps them onto our own
builders. Anything else in the file is refused with :class:`UnsafePickleError`.

Two container layouts exist:

* legacy (``_use_new_zipfile_serialization=False``, and every file before torch 1.6): a sequence
  of pickles ``magic, protocol, sys_info, state_dict, storage_keys`` followed by the raw storages,
  each as a little-endian int64 element count and then the bytes;
* zip (torch >= 1.6): ``<root>/data.pkl`` plus one ``<root>/data/<key>`` entry per storage.
"""

from __future__ import annotations

import collections
import io
import pickle
import struct
import tarfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
LEGACY_PROTOCOL = 1001


class UnsafePickleError(pickle.UnpicklingError):
    """The file names a class or function that a plain state_dict never needs."""


class PthFormatError(ValueError):
    """The file is not a state_dict in a layout this reader understands."""


# torch storage type name -> numpy dtype (little-endian, as torch writes on every platform we run).
_STORAGE_DTYPES: dict[str, np.dtype] = {
    "FloatStorage": np.dtype("<f4"),
    "DoubleStorage": np.dtype("<f8"),
    "HalfStorage": np.dtype("<f2"),
    "LongStorage": np.dtype("<i8"),
    "IntStorage": np.dtype("<i4"),
    "ShortStorage": np.dtype("<i2"),
    "CharStorage": np.dtype("i1"),
    "ByteStorage": np.dtype("u1"),
    "BoolStorage": np.dtype("?"),
}


@dataclass(frozen=True)
class _StorageType:
    dtype: np.dtype


@dataclass
class _StorageRef:
    """A storage named in the pickle; its bytes are read after unpickling (legacy) or on demand."""

    key: str
    dtype: np.dtype
    numel: int


@dataclass
class _TensorRef:
    storage: _StorageRef
    offset: int
    size: tuple[int, ...]
    stride: tuple[int, ...]


def _rebuild_tensor(storage, storage_offset, size, stride, *_ignored):
    # Covers _rebuild_tensor_v2(storage, offset, size, stride, requires_grad, backward_hooks[, metadata])
    # and the older _rebuild_tensor(storage, offset, size, stride).
    return _TensorRef(storage, int(storage_offset), tuple(size), tuple(stride))


def _rebuild_parameter(data, *_ignored):
    # A Parameter saved inside a state_dict is just its data tensor.
    return data


_ALLOWED_GLOBALS = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
    ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    **{("torch", name): _StorageType(dtype) for name, dtype in _STORAGE_DTYPES.items()},
}


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, storages: dict[str, _StorageRef]):
        super().__init__(file)
        self._storages = storages

    def find_class(self, module, name):
        try:
            return _ALLOWED_GLOBALS[(module, name)]
        except KeyError:
            raise UnsafePickleError(
                f"refusing to load {module}.{name}: not on the state_dict allow-list"
            ) from None

    def persistent_load(self, pid):
        # legacy: ('storage', storage_type, key, location, numel, view_metadata)
        # zip:    ('storage', storage_type, key, location, numel)
        if not isinstance(pid, tuple) or len(pid) < 5 or pid[0] != "storage":
            raise PthFormatError(f"unexpected persistent id {pid!r}")
        storage_type, key, numel = pid[1], str(pid[2]), int(pid[4])
        if not isinstance(storage_type, _StorageType):
            raise PthFormatError(f"unexpected storage type {storage_type!r}")
        if len(pid) > 5 and pid[5] is not None:
            raise PthFormatError("storage views are not supported")
        ref = self._storages.get(key)
        if ref is None:
            ref = self._storages[key] = _StorageRef(key, storage_type.dtype, numel)
        return ref


class _PlainUnpickler(_RestrictedUnpickler):
    """For the small header pickles of the legacy layout: no globals at all."""

    def find_class(self, module, name):
        raise UnsafePickleError(f"refusing to load {module}.{name} in a header record")

    def persistent_load(self, pid):
        raise PthFormatError("not a PyTorch state_dict file (storage reference in a header record)")


def _materialise(obj, storage_bytes: dict[str, np.ndarray]):
    if isinstance(obj, _TensorRef):
        flat = storage_bytes[obj.storage.key]
        if not obj.size:
            return np.array(flat[obj.offset])
        itemsize = flat.dtype.itemsize
        last = obj.offset + sum((n - 1) * s for n, s in zip(obj.size, obj.stride))
        if last >= flat.size or min(obj.stride) < 0:
            raise PthFormatError("tensor runs past the end of its storage")
        view = np.lib.stride_tricks.as_strided(
            flat[obj.offset :], shape=obj.size, strides=[s * itemsize for s in obj.stride]
        )
        return np.ascontiguousarray(view)
    if isinstance(obj, dict):
        return collections.OrderedDict((k, _materialise(v, storage_bytes)) for k, v in obj.items())
    raise PthFormatError(f"expected a state_dict of tensors, found {type(obj).__name__}")


def _load_legacy(f: io.BufferedIOBase) -> dict[str, np.ndarray]:
    header = _PlainUnpickler(f, {})
    if header.load() != LEGACY_MAGIC:
        raise PthFormatError("not a PyTorch state_dict file (bad magic number)")
    if _PlainUnpickler(f, {}).load() != LEGACY_PROTOCOL:
        raise PthFormatError("unsupported legacy protocol version")
    sys_info = _PlainUnpickler(f, {}).load()
    if not sys_info.get("little_endian", True):
        raise PthFormatError("big-endian files are not supported")
    storages: dict[str, _StorageRef] = {}
    state = _RestrictedUnpickler(f, storages).load()
    keys = _PlainUnpickler(f, {}).load()
    storage_bytes = {}
    for key in keys:
        ref = storages[str(key)]
        (numel,) = struct.unpack("<q", f.read(8))
        if numel != ref.numel:
            raise PthFormatError(f"storage {key}: {numel} elements on disk, {ref.numel} expected")
        nbytes = numel * ref.dtype.itemsize
        raw = f.read(nbytes)
        if len(raw) != nbytes:
            raise PthFormatError(f"storage {key} is truncated")
        storage_bytes[ref.key] = np.frombuffer(raw, dtype=ref.dtype)
    return _materialise(state, storage_bytes)


def _load_zip(zf: zipfile.ZipFile) -> dict[str, np.ndarray]:
    pkl_names = [n for n in zf.namelist() if n.endswith("/data.pkl") or n == "data.pkl"]
    if len(pkl_names) != 1:
        raise PthFormatError("zip file without exactly one data.pkl")
    root = pkl_names[0][: -len("data.pkl")]
    storages: dict[str, _StorageRef] = {}
    state = _RestrictedUnpickler(io.BytesIO(zf.read(pkl_names[0])), storages).load()
    storage_bytes = {}
    for key, ref in storages.items():
        raw = zf.read(f"{root}data/{key}")
        if len(raw) != ref.numel * ref.dtype.itemsize:
            raise PthFormatError(f"storage {key} has {len(raw)} bytes, expected {ref.numel} elements")
        storage_bytes[key] = np.frombuffer(raw, dtype=ref.dtype)
    return _materialise(state, storage_bytes)


def load_state_dict(path: str | Path) -> dict[str, np.ndarray]:
    """Return the file's ``name -> ndarray`` mapping, in the file's order."""
    path = Path(path)
    if zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as zf:
            return _load_zip(zf)
    if tarfile.is_tarfile(path):
        raise PthFormatError(
            f"{path}: the tar layout of torch < 0.4 is not supported; re-save it with a newer torch"
        )
    with open(path, "rb") as f:
        try:
            return _load_legacy(f)
        except UnsafePickleError:
            raise
        except (pickle.UnpicklingError, EOFError, struct.error) as exc:
            raise PthFormatError(f"{path} is not a PyTorch state_dict file ({exc})") from exc
