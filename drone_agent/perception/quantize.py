"""The detector network in int8: post-training static quantisation (torch.ao, FX graph mode).

``drone-agent quantize`` (training/quantize_cli.py) calibrates a checkpoint's network on frames of a
data set and writes a copy of the checkpoint with an ``"int8"`` entry::

    {"backend": "x86", "state_dict": the converted network's state, "float_sha256": fingerprint of
     the float detector weights it was made from, "relu6": "fused", "calibration": {...}}

Only the network (backbone, neck, heads: what ``forward`` runs) is int8, with per-channel
symmetric weights and per-tensor activations (histogram observer, full 8-bit range).
``"relu6": "fused"`` (what ``drone-agent quantize`` writes): each convolution followed by ReLU6 runs as one
int8 conv + ReLU whose output range [0, m] ends at m <= 6 (its observer sees the values clamped at
6), so the 8-bit saturation is the clamp. That is ReLU6, with all 256 codes on [0, m] instead of
about half of them spent on the negative values the activation removes. An entry without the key
(the int8 entries of the shipped ``poinet.pt`` and ``default.pt``) keeps a separate int8 ReLU6 after each of those convolutions, as it was
calibrated. The network's outputs come back as float, so the box generator, the box refiner and ActivityNet run as before on a
dequantised F_t. The float weights stay in ``state_dict``: training from the file, ONNX export
and ``Perception.load(..., int8=False)`` use them.

``load_int8`` rebuilds the converted graph and loads the stored state. It returns None, with a
logged warning, where the int8 network cannot run: this torch has no ``x86`` quantised engine
(an ARM board, for example) or no torch.ao quantisation (deprecated upstream in favour of
torchao; torch 2.13, the pinned version, has it), or the float weights are no longer the ones it was made from (a
file edited after quantisation). The float network then runs: slower, never wrong.
"""

from __future__ import annotations

import copy
import hashlib
import logging
import warnings
from collections.abc import Iterable

import torch
from torch import Tensor, nn

from common.errors import WeightsError

log = logging.getLogger(__name__)

BACKEND = "x86"  # torch's quantised engine on x86 (fbgemm + oneDNN)
# torch warns that quantised tensors (and the storage they load through) are deprecated (torch.ao plans
# to move them to torchao) and, once per process, that the inputs of F_t's concatenation have
# different scales (they come from four convolutions). None is news to a user: the measured accuracy of
# the int8 files includes the last.
_QUIET = (r".*quantized tensor creation functions.*", r"All inputs of this cat operator.*", r"TypedStorage is deprecated.*")
for _message in _QUIET:
    warnings.filterwarnings("ignore", message=_message, category=UserWarning)


class TupleOutputs(nn.Module):
    """A detector whose forward returns its outputs as a tuple in ``OUTPUTS`` order (what
    TorchScript and FX trace well)."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, x: Tensor) -> tuple[Tensor, ...]:
        out = self.model(x)
        return tuple(out[k] for k in self.model.OUTPUTS)


RELU6_MAX = 6.0


def _qconfig(activation_observer):
    from functools import partial  # noqa: PLC0415

    from torch.ao.quantization import QConfig  # noqa: PLC0415
    from torch.ao.quantization.observer import PerChannelMinMaxObserver  # noqa: PLC0415

    return QConfig(activation=partial(activation_observer, reduce_range=False),
                   weight=partial(PerChannelMinMaxObserver, dtype=torch.qint8, qscheme=torch.per_channel_symmetric))


def _capped_observer():
    """A histogram observer of a ReLU output that sees (and passes on, during calibration) the
    values clamped at 6: what ReLU6 gives. Its range then ends at 6 or below."""
    from torch.ao.quantization.observer import HistogramObserver  # noqa: PLC0415

    class ReLU6Observer(HistogramObserver):
        def forward(self, x: Tensor) -> Tensor:
            return super().forward(x.clamp(max=RELU6_MAX))

    return ReLU6Observer


def qconfig_mapping(capped: Iterable[str] = ()):
    """Per-channel symmetric int8 weights, per-tensor uint8 activations over the full range
    (``reduce_range`` off: on CPUs with VNNI, as this project's, the full range cannot saturate;
    ``load_int8`` warns on one without). The modules named in ``capped`` (convolutions whose ReLU6
    became a ReLU, ``relu6_as_relu``) observe their outputs clamped at 6. The sigmoid of R stays float."""
    from torch.ao.quantization import QConfigMapping  # noqa: PLC0415
    from torch.ao.quantization.observer import HistogramObserver  # noqa: PLC0415

    mapping = QConfigMapping().set_global(_qconfig(HistogramObserver)).set_object_type(torch.sigmoid, None)
    capped_qconfig = _qconfig(_capped_observer())
    for name in capped:
        mapping = mapping.set_module_name(name, capped_qconfig)
    return mapping


def relu6_as_relu(model: nn.Module) -> list[str]:
    """Replace, in place, each ReLU6 that directly follows a Conv2d (or Conv2d + BatchNorm2d) in an
    nn.Sequential with a ReLU, so FX fuses it into the convolution; the names of those convolutions."""
    convs = []
    for prefix, module in model.named_modules():
        if not isinstance(module, nn.Sequential):
            continue
        names = list(module._modules)
        for i, name in enumerate(names):
            if not isinstance(module._modules[name], nn.ReLU6):
                continue
            j = i - 1
            if j >= 0 and isinstance(module._modules[names[j]], nn.BatchNorm2d):
                j -= 1
            if j >= 0 and isinstance(module._modules[names[j]], nn.Conv2d):
                module._modules[name] = nn.ReLU()
                convs.append(f"{prefix}.{names[j]}" if prefix else names[j])
    return convs


def weights_fingerprint(model: nn.Module) -> str:
    """sha256 of a detector's float weights (names, shapes and values, refiner excluded: it stays float)."""
    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        if name.startswith("box_refiner."):
            continue
        h.update(name.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.detach().contiguous().cpu().numpy().tobytes())
    return h.hexdigest()


def _prepared(model: nn.Module, example: Tensor, fuse_relu6: bool):
    from torch.ao.quantization.quantize_fx import prepare_fx  # noqa: PLC0415

    torch.backends.quantized.engine = BACKEND
    net = TupleOutputs(copy.deepcopy(model))  # the float model is kept as it is
    capped = ["model." + name for name in relu6_as_relu(net.model)] if fuse_relu6 else []
    return prepare_fx(net.eval(), qconfig_mapping(capped), example_inputs=(example,))


def quantise(model: nn.Module, inputs: Iterable[Tensor]) -> nn.Module:
    """The int8 network of an (unfused, float) detector, calibrated on ``inputs`` (each (1, 3, H, W),
    as ``Perception.prepare`` makes them). Returns a GraphModule that maps x to the outputs tuple."""
    from torch.ao.quantization.quantize_fx import convert_fx  # noqa: PLC0415

    inputs = iter(inputs)
    first = next(inputs, None)
    if first is None:
        raise ValueError("expected at least one calibration input, got none")
    prepared = _prepared(model, first, fuse_relu6=True)
    with torch.no_grad():
        prepared(first)
        for x in inputs:
            prepared(x)
    return convert_fx(prepared).eval()


def int8_entry(model: nn.Module, quantised: nn.Module, calibration: dict) -> dict:
    """The checkpoint's "int8" entry for ``quantised`` made from ``model``."""
    return {"backend": BACKEND, "state_dict": quantised.state_dict(), "float_sha256": weights_fingerprint(model),
            "relu6": "fused", "calibration": calibration}


def cpu_has_vnni(cpuinfo: str = "/proc/cpuinfo") -> bool | None:
    """Whether this x86 CPU has VNNI (AVX-512 or AVX), from Linux's cpuinfo flags; None where unknown."""
    try:
        with open(cpuinfo, encoding="utf-8", errors="replace") as f:
            flags = next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), None)
    except OSError:
        return None
    return None if flags is None else bool({"avx512_vnni", "avx_vnni"} & set(flags))


def load_int8(model: nn.Module, entry: dict, where: str) -> nn.Module | None:
    """The int8 network stored in a checkpoint's "int8" ``entry`` for the float ``model`` (unfused),
    or None (logged) where it cannot run here. WeightsError for an entry that is malformed."""
    if not isinstance(entry, dict) or not isinstance(entry.get("state_dict"), dict):
        raise WeightsError(f"expected an int8 entry with a state_dict in {where}, got {type(entry).__name__}")
    backend = entry.get("backend")
    if backend not in torch.backends.quantized.supported_engines:
        log.warning("running the float network of %s: its int8 network needs torch's %r quantised engine, "
                    "this torch has %s", where, backend, torch.backends.quantized.supported_engines)
        return None
    if entry.get("float_sha256") != weights_fingerprint(model):
        log.warning("running the float network of %s: its int8 network was made from other float weights "
                    "(the file was changed after `drone-agent quantize`; quantise it again)", where)
        return None
    try:
        from torch.ao.quantization.quantize_fx import convert_fx  # noqa: PLC0415
    except ImportError as exc:  # torch.ao's quantisation is deprecated upstream: a later torch may lack it
        log.warning("running the float network of %s: this torch cannot build its int8 network (%s)", where, exc)
        return None
    relu6 = entry.get("relu6", "separate")
    if relu6 not in ("fused", "separate"):
        raise WeightsError(f"expected the int8 entry's relu6 to be 'fused' or absent in {where}, got {relu6!r}")
    prepared = _prepared(model, torch.zeros(1, 3, 64, 64), fuse_relu6=relu6 == "fused")
    with torch.no_grad():
        prepared(torch.rand(1, 3, 64, 64, generator=torch.Generator().manual_seed(0)))  # observers need one pass
    quantised = convert_fx(prepared)
    try:
        quantised.load_state_dict(entry["state_dict"], strict=True)
    except RuntimeError as exc:
        raise WeightsError(f"expected an int8 state that fits the network of {where}, got: {str(exc)[:400]}") from exc
    for module in quantised.modules():  # a separate int8 ReLU6 (the older entries): the same clamp without
        if isinstance(module, nn.ReLU6):  # the in-place op's copy back into its input (3 ms a frame)
            module.inplace = False
    log.info("%s: the detector network runs in int8 (%s backend)", where, backend)
    if cpu_has_vnni() is False:  # the full 8-bit activation range can saturate int16 sums without VNNI
        log.warning("%s: this CPU has no VNNI, so int8 results may differ from the measured ones; --float runs the "
                    "float network", where)
    return quantised.eval()
