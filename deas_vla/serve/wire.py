"""Isaac-GR00T's three wire formats, read without running anything the peer sent.

Every GR00T request is one ZeroMQ message holding ``{"endpoint": str, "data": ..., "api_token":
str}`` (``data`` and ``api_token`` optional), serialised in one of (Isaac-GR00T names):

* ``"torch"``: N1.5's first ``TorchSerializer`` (``gr00t/eval/service.py``): ``torch.save`` of the
  dict, which upstream reads back with ``torch.load(weights_only=False)``, i.e. plain pickle. Here
  it is read with ``torch.load(weights_only=True)`` (PyTorch's unpickler that builds only tensors,
  containers and primitives), allowing numpy's array reconstructor and dtypes and nothing else.
* ``"msgpack"``: N1.5's later ``MsgSerializer`` (same file): msgpack, arrays as
  ``{"__ndarray_class__": True, "as_npy": <np.save bytes, allow_pickle=False>}``, modality configs
  as ``{"__ModalityConfig_class__": True, "as_json": <JSON text>}``.
* ``"msgpack-numpy"``: N1.6 / N1.7's ``MsgSerializer`` (``gr00t/policy/server_client.py``):
  msgpack_numpy, arrays as ``{b"nd": True, b"type": dtype.str, b"kind": b"", b"shape": [...],
  b"data": <raw bytes>}`` (numpy scalars with ``b"nd": False``), modality configs as
  ``{"__ModalityConfig__": True, "as_json": {...}}``. msgpack_numpy sends object arrays pickled
  (``b"kind": b"O"``) and its decoder unpickles them: refused here.

Arrays are checked before anything is allocated: the declared shape times the item size must be
exactly the bytes sent and at most :attr:`Limits.max_array_bytes`; object, structured and
sub-array dtypes are refused. A reply goes back in the request's format.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from deas_vla.errors import DeasError

FORMATS = ("torch", "msgpack", "msgpack-numpy")
ZIP_MAGIC = b"PK\x03\x04"  # torch.save's container


class WireError(DeasError):
    """A request that cannot be read (the server answers ``{"error": ...}`` and keeps serving)."""


@dataclass(frozen=True)
class Limits:
    """What one request may hold."""

    max_request_bytes: int = 64 << 20
    max_array_bytes: int = 32 << 20
    max_ndim: int = 6
    max_rows: int = 64
    max_n: int = 64


@dataclass
class ModalityConfig:
    """GR00T's ``ModalityConfig`` as it travels: ``delta_indices``, ``modality_keys`` and any other
    field the peer sent (kept so that a proxied config goes back unchanged)."""

    delta_indices: list[int]
    modality_keys: list[str]
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_fields(cls, fields: Any, what: str) -> ModalityConfig:
        if not isinstance(fields, dict) or "modality_keys" not in fields:
            raise WireError(f"{what}: a modality config without modality_keys ({fields!r:.200})")
        rest = {k: v for k, v in fields.items() if k not in ("delta_indices", "modality_keys")}
        return cls(list(fields.get("delta_indices") or []), list(fields["modality_keys"]), rest)

    def fields(self) -> dict[str, Any]:
        return {
            "delta_indices": list(self.delta_indices),
            "modality_keys": list(self.modality_keys),
            **self.extra,
        }


def modality_fields(config: Any) -> dict[str, Any]:
    """The fields of any modality-config object (GR00T's pydantic / dataclass one, or this module's)."""
    if isinstance(config, ModalityConfig):
        return config.fields()
    if callable(getattr(config, "model_dump", None)):  # N1.5: a pydantic model
        return json.loads(json.dumps(config.model_dump(mode="json")))
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return json.loads(json.dumps(dataclasses.asdict(config), default=str))
    if isinstance(config, dict):
        return dict(config)
    return {
        "delta_indices": list(getattr(config, "delta_indices", [])),
        "modality_keys": list(getattr(config, "modality_keys", [])),
    }


# ---- arrays ---------------------------------------------------------------------------------------
def _safe_dtype(spec: Any, what: str) -> np.dtype:
    if isinstance(spec, bytes):
        spec = spec.decode("ascii", "replace")
    if not isinstance(spec, str):
        raise WireError(
            f"{what}: array dtype {spec!r:.80} is not a dtype string (structured arrays are refused)"
        )
    try:
        dtype = np.dtype(spec)
    except (TypeError, ValueError) as exc:
        raise WireError(f"{what}: unknown array dtype {spec!r:.80}") from exc
    if dtype.hasobject or dtype.names is not None or dtype.shape != () or dtype.kind == "V":
        raise WireError(
            f"{what}: array dtype {dtype} is refused (object and structured arrays travel as pickle); "
            "send numeric, bool or string arrays"
        )
    return dtype


def _checked_shape(shape: Any, dtype: np.dtype, nbytes: int, limits: Limits, what: str) -> tuple[int, ...]:
    if not isinstance(shape, (list, tuple)) or not all(isinstance(s, int) and s >= 0 for s in shape):
        raise WireError(f"{what}: array shape {shape!r:.80} is not a list of sizes")
    if len(shape) > limits.max_ndim:
        raise WireError(f"{what}: array of {len(shape)} dims, more than the limit of {limits.max_ndim}")
    want = math.prod(shape) * dtype.itemsize
    if want > limits.max_array_bytes:
        raise WireError(
            f"{what}: array of shape {tuple(shape)} {dtype} is {want} bytes, over the limit of "
            f"{limits.max_array_bytes} (--max-array-mb)"
        )
    if want != nbytes:
        raise WireError(
            f"{what}: array of shape {tuple(shape)} {dtype} needs {want} bytes but {nbytes} were sent"
        )
    return tuple(shape)


def _from_npy(buf: Any, limits: Limits) -> np.ndarray:
    what = "__ndarray_class__"
    if not isinstance(buf, bytes):
        raise WireError(f"{what} without as_npy bytes")
    f = io.BytesIO(buf)
    try:
        version = np.lib.format.read_magic(f)
        read = (
            np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        )
        shape, fortran, dtype = read(f, max_header_size=10_000)
    except (ValueError, TypeError, SyntaxError, EOFError) as exc:
        raise WireError(f"{what}: as_npy is not an .npy array ({exc})") from exc
    dtype = _safe_dtype(dtype.str, what)
    offset = f.tell()
    shape = _checked_shape(list(shape), dtype, len(buf) - offset, limits, what)
    flat = np.frombuffer(buf, dtype=dtype, count=math.prod(shape), offset=offset)
    return flat.reshape(shape, order="F" if fortran else "C").copy()


def _from_msgpack_numpy(obj: dict, limits: Limits) -> Any:
    def get(key: str) -> Any:
        return obj.get(key.encode(), obj.get(key))

    kind = get("kind")
    if kind in (b"O", "O", b"V", "V"):
        raise WireError(
            "msgpack-numpy array of kind 'O'/'V' refused: msgpack_numpy sends those pickled; send numeric, "
            "bool or string arrays"
        )
    data = get("data")
    if not isinstance(data, bytes):
        raise WireError("msgpack-numpy array without its data bytes")
    dtype = _safe_dtype(get("type"), "msgpack-numpy array")
    if get("nd") is True:
        shape = _checked_shape(get("shape"), dtype, len(data), limits, "msgpack-numpy array")
        return np.frombuffer(data, dtype=dtype).reshape(shape).copy()
    if len(data) != dtype.itemsize:
        raise WireError(f"msgpack-numpy scalar of dtype {dtype} with {len(data)} bytes")
    return np.frombuffer(data, dtype=dtype)[0]


# ---- decoding -------------------------------------------------------------------------------------
_TORCH_NAMES = ("numpy._core.multiarray._reconstruct", "numpy.core.multiarray._reconstruct")


def _torch_load(raw: bytes) -> Any:
    import torch

    try:
        from numpy._core.multiarray import _reconstruct
    except ImportError:  # numpy < 2
        from numpy.core.multiarray import _reconstruct

    allowed: list[Any] = [(_reconstruct, name) for name in _TORCH_NAMES]
    dtype_classes = getattr(np, "dtypes", None)  # numpy >= 1.25 pickles dtypes by these classes
    allowed += [np.ndarray, np.dtype] + [
        getattr(dtype_classes, n) for n in getattr(dtype_classes, "__all__", [])
    ]
    try:
        with torch.serialization.safe_globals(allowed):
            return torch.load(io.BytesIO(raw), weights_only=True, map_location="cpu")
    except Exception as exc:  # torch raises UnpicklingError, RuntimeError, ... for what it will not build
        raise WireError(
            "a torch.save (TorchSerializer) request that PyTorch's weights-only loader refuses "
            f"({str(exc).splitlines()[0][:200]}); this server never unpickles requests: switch the client to "
            "msgpack (Isaac-GR00T's MsgSerializer in gr00t/eval/service.py, the serializer of every release "
            "since N1.5's first; or send numpy arrays, lists, str and numbers only)"
        ) from exc


def decode(raw: bytes, limits: Limits) -> tuple[Any, str | None]:
    """A request's bytes -> ``(object, format)``; format ``None`` when it held no array (plain msgpack)."""
    if len(raw) > limits.max_request_bytes:
        raise WireError(f"request of {len(raw)} bytes, over the limit of {limits.max_request_bytes}")
    if raw[:4] == ZIP_MAGIC:
        return _torch_load(raw), "torch"
    import msgpack

    seen: set[str] = set()

    def hook(obj: dict) -> Any:
        if "__ndarray_class__" in obj:
            seen.add("msgpack")
            return _from_npy(obj.get("as_npy"), limits)
        if b"nd" in obj or "nd" in obj:
            seen.add("msgpack-numpy")
            return _from_msgpack_numpy(obj, limits)
        if "__ModalityConfig_class__" in obj:
            seen.add("msgpack")
            text = obj.get("as_json")
            try:
                return ModalityConfig.from_fields(json.loads(text), "__ModalityConfig_class__")
            except (TypeError, ValueError) as exc:
                raise WireError(
                    f"__ModalityConfig_class__ with as_json {text!r:.100} that is not JSON"
                ) from exc
        if "__ModalityConfig__" in obj:
            seen.add("msgpack-numpy")
            return ModalityConfig.from_fields(obj.get("as_json"), "__ModalityConfig__")
        return obj

    try:
        value = msgpack.unpackb(raw, object_hook=hook, raw=False)
    except WireError:
        raise
    except Exception as exc:  # msgpack's ExtraData, FormatError, StackError, ValueError, ...
        raise WireError(
            f"request is neither msgpack nor torch.save bytes ({type(exc).__name__}: {str(exc)[:120]})"
        ) from exc
    fmt = "msgpack-numpy" if "msgpack-numpy" in seen else ("msgpack" if seen else None)
    return value, fmt


# ---- encoding -------------------------------------------------------------------------------------
def _npy_bytes(a: np.ndarray) -> bytes:
    out = io.BytesIO()
    np.save(out, a, allow_pickle=False)
    return out.getvalue()


def encode(obj: Any, fmt: str) -> bytes:
    """``obj`` in wire format ``fmt`` (one of :data:`FORMATS`)."""
    if fmt == "torch":
        import torch

        out = io.BytesIO()
        torch.save(obj, out)
        return out.getvalue()
    import msgpack

    def default(x: Any) -> Any:
        if isinstance(x, np.ndarray):
            if fmt == "msgpack":
                return {"__ndarray_class__": True, "as_npy": _npy_bytes(x)}
            a = np.ascontiguousarray(x)
            return {
                b"nd": True,
                b"type": a.dtype.str,
                b"kind": b"",
                b"shape": list(a.shape),
                b"data": a.tobytes(),
            }
        if isinstance(x, np.generic):
            return x.item()
        if isinstance(x, ModalityConfig) or hasattr(x, "modality_keys"):
            fields = modality_fields(x)
            if fmt == "msgpack":
                return {"__ModalityConfig_class__": True, "as_json": json.dumps(fields)}
            return {"__ModalityConfig__": True, "as_json": fields}
        raise TypeError(f"cannot serialise {type(x).__name__}")

    return msgpack.packb(obj, default=default)
