"""Layers for the MLPs: an ``nn.Linear`` whose weight gradient is computed in the faster GEMM layout
(:class:`Linear`), a whole ReLU/tanh MLP computed block by block while its activations stay in cache
(:class:`FusedMLP`), and the dueling head of a Q-network (:class:`DuelingHead`).

Why ``Linear``: for ``out = x @ W.T`` autograd computes ``dW = grad.T @ x`` so that ``dW`` has ``W``'s memory layout.
When the layer widens (``in_features < out_features``, e.g. a 10-dim observation into 256 units) and the batch is
long (20,000 agent samples), MKL runs that product 3-5x slower than the equal ``(x.T @ grad).T`` on the 2-core
AVX2 machines we target; at BenchMARL's batch settings this one product cost ~8% of a DQN update. The result
is the same up to float rounding order.

Why ``FusedMLP``: layer by layer, every 20,000 x 256 activation and gradient (20 MB, beyond the L2 and most of the
L3) is written to memory and read back by the next op, and the thin layers (10 inputs, 9 outputs) run at a
fraction of the GEMM rate because they only move memory. Walking the layers one block of rows at a time keeps a
block's activations in the L2 between the products, the bias and the activation, and no full-size gradient of a
hidden layer is ever materialised. Where a C++ compiler and ninja are at hand the pass is compiled
(``fused_mlp.cpp``, built once per machine into torch's extension cache, :func:`fused_kernel`): each core then walks
its own range of blocks with single-threaded products and hand-written loops for the thin layers, with no
fork/join per product and no Python per block; elsewhere the same blocked pass runs op by op from Python.
"""

from __future__ import annotations

import functools
import hashlib
import os
import warnings
from pathlib import Path
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn
from torchrl.modules import MLP, MultiAgentMLP


class _WideningAffine(torch.autograd.Function):
    """``x @ W.T + b`` for 2-D ``x`` with ``dW = (x.T @ grad).T`` (vmap-able, so DTDE's per-agent nets can use it)."""

    generate_vmap_rule = True

    @staticmethod
    def forward(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        return F.linear(x, weight, bias)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        x, weight, bias = inputs
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        x, weight = ctx.saved_tensors
        grad_x = grad_w = grad_b = None
        if ctx.needs_input_grad[0]:
            grad_x = grad.mm(weight)
        if ctx.needs_input_grad[1]:
            grad_w = x.t().mm(grad).t().contiguous()
        if ctx.has_bias and ctx.needs_input_grad[2]:
            grad_b = grad.sum(0)
        return grad_x, grad_w, grad_b


class Linear(nn.Linear):
    """Drop-in ``nn.Linear`` (same parameters, same state dict) with a faster backward for widening layers.

    Example::

        layer = Linear(10, 256)
        layer(torch.randn(20_000, 10)).sum().backward()   # layer.weight.grad as nn.Linear would give
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.in_features < self.out_features and torch.is_grad_enabled():
            # The Function works on 2-D tensors; flattening outside it keeps its own output a non-view.
            out = _WideningAffine.apply(x.reshape(-1, self.in_features), self.weight, self.bias)
            return out.view(*x.shape[:-1], self.out_features)
        return F.linear(x, self.weight, self.bias)


def _tanh_(x: torch.Tensor) -> torch.Tensor:
    """tanh in place as ``2·sigmoid(2x) − 1``: within 2e-7 of ``torch.tanh`` in float32. On the AVX2 CPU we
    measured, ATen's tanh costs ~6 ns an element, about as much as a 256-wide layer's matrix product per row;
    this form took 0.7 ms instead of 1.6 ms on a 1,024 x 256 block (1 thread)."""
    return x.mul_(2).sigmoid_().mul_(2).sub_(1)


# The backwards are named module functions, not lambdas or the ATen op objects themselves, so that a FusedMLP
# pickles: collector worker processes (trainer.collector_workers > 1) receive the policy that way.
def _relu_backward(grad: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    return torch.ops.aten.threshold_backward(grad, out, 0)


def _tanh_backward(grad: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    return torch.ops.aten.tanh_backward(grad, out)


#: Rows per block of :class:`FusedMLP`: a block's 256-wide activations (1 MiB at 1,024 rows) fit one core's L2.
BLOCK_ROWS = 1024


class FusedActivation(NamedTuple):
    """An activation :class:`FusedMLP` computes: its ``model.activation`` name (the compiled pass's name for it
    too), its in-place forward and its backward from the saved output, ``backward(grad, out)``."""

    name: str
    forward: Any
    backward: Any


#: The activations :class:`FusedMLP` computes, by module class.
FUSED_ACTIVATIONS: dict[type[nn.Module], FusedActivation] = {
    nn.ReLU: FusedActivation("relu", torch.relu_, _relu_backward),
    nn.Tanh: FusedActivation("tanh", _tanh_, _tanh_backward),
}

#: The compiled module's sources: FusedMLP's pass, and the categorical policy head's (one build, one module).
_KERNEL_SOURCES = tuple(Path(__file__).with_name(name) for name in ("fused_mlp.cpp", "fused_categorical.cpp"))
#: The dtypes the compiled kernel computes (others run the Python blocked pass).
KERNEL_DTYPES = (torch.float32, torch.float64)


@functools.cache
def fused_kernel() -> Any | None:
    """The compiled blocked pass of :class:`FusedMLP` (``fused_mlp.cpp``) and the categorical head's pass
    (``fused_categorical.cpp``), or ``None`` where it cannot be built.

    The first call on a machine compiles it with torch's C++ extension builder (a C++ compiler with OpenMP and
    ``ninja`` on ``PATH``; about a minute) into torch's extension cache (``TORCH_EXTENSIONS_DIR``, by default
    ``~/.cache/torch_extensions``), as ``scarlib_fused_mlp_<hash of the sources>``; later processes load that
    build. Where the build fails, a warning says why and FusedMLP runs the same blocked pass from Python (slower).

    Example::

        kernel = fused_kernel()   # None without a compiler: FusedMLP still works
    """
    from torch.utils import cpp_extension

    try:
        # One build per version of the sources, shared by every checkout: the sources are copied to a path named by
        # their hash, so a checkout elsewhere reuses the build, and two versions running at once never rebuild or
        # overwrite each other's.
        sources = [path.read_bytes() for path in _KERNEL_SOURCES]
        digest = hashlib.sha256(b"".join(hashlib.sha256(source).digest() for source in sources)).hexdigest()
        name = f"scarlib_fused_mlp_{digest[:12]}"
        build_dir = Path(cpp_extension._get_build_directory(name, verbose=False))
        stable = [build_dir / path.name for path in _KERNEL_SOURCES]
        for copy, source in zip(stable, sources, strict=True):
            if not copy.exists() or copy.read_bytes() != source:
                partial = copy.with_name(f"{copy.name}.{os.getpid()}.part")
                partial.write_bytes(source)
                os.replace(partial, copy)  # whole or absent, for a process reading it at the same time
        return cpp_extension.load(
            name=name,
            sources=[str(copy) for copy in stable],
            build_directory=str(build_dir),
            extra_cflags=["-O3", "-fopenmp"],
            extra_ldflags=["-fopenmp"],
        )
    except (OSError, RuntimeError, ImportError) as err:  # no compiler or ninja, a failed build or load
        reason = (str(err).strip().splitlines() or [type(err).__name__])[-1]
        warnings.warn(
            f"model.linear='fused': the compiled kernel could not be built ({reason}); "
            "FusedMLP runs its blocked pass from Python instead (slower)",
            stacklevel=2,
        )
        return None


def _blocked_forward(x: torch.Tensor, act: Any, weights, biases) -> list[torch.Tensor]:
    """Every layer's output ``[M, out_i]`` (hidden ones activated in place by ``act``), one block of rows at a time."""
    outs = [x.new_empty(x.shape[0], w.shape[0]) for w in weights]
    last = len(weights) - 1
    for start in range(0, x.shape[0], BLOCK_ROWS):
        rows = slice(start, start + BLOCK_ROWS)
        inp = x[rows]
        for i, (weight, bias) in enumerate(zip(weights, biases, strict=True)):
            out = outs[i][rows]
            torch.addmm(bias, inp, weight.t(), out=out)
            if i < last:
                act(out)
            inp = out
    return outs


class _FusedMLPFunction(torch.autograd.Function):
    """``FusedMLP``'s forward and backward over 2-D ``x``; saves ``x`` and the hidden outputs, as autograd would."""

    @staticmethod
    def forward(
        ctx, x: torch.Tensor, activation: FusedActivation, kernel: Any, *weights_and_biases: torch.Tensor
    ) -> torch.Tensor:
        weights, biases = weights_and_biases[0::2], weights_and_biases[1::2]
        ctx.activation, ctx.kernel = activation, kernel
        if kernel is not None:
            outs = kernel.forward(x, list(weights), list(biases), activation.name, BLOCK_ROWS)
        else:
            outs = _blocked_forward(x, activation.forward, weights, biases)
        ctx.depth = len(weights)
        ctx.save_for_backward(x, *weights, *outs[:-1])
        return outs[-1]

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        saved = ctx.saved_tensors
        depth = ctx.depth
        x, weights, hidden = saved[0], saved[1 : 1 + depth], saved[1 + depth :]
        if ctx.kernel is not None:
            grads_x_w_b = ctx.kernel.backward(
                grad, x, list(weights), list(hidden), ctx.activation.name, ctx.needs_input_grad[0], BLOCK_ROWS
            )
            return (grads_x_w_b[0] if ctx.needs_input_grad[0] else None, None, None, *grads_x_w_b[1:])
        # A widening layer's weight gradient is accumulated transposed: (x.T @ grad) is the fast GEMM layout.
        widening = [w.shape[1] < w.shape[0] for w in weights]
        grad_w = [x.new_zeros(w.shape[::-1] if wide else w.shape) for w, wide in zip(weights, widening, strict=True)]
        grad_b = [x.new_zeros(w.shape[0]) for w in weights]
        grad_x = x.new_empty(x.shape) if ctx.needs_input_grad[0] else None
        grad = grad.contiguous()
        for start in range(0, x.shape[0], BLOCK_ROWS):
            rows = slice(start, start + BLOCK_ROWS)
            g = grad[rows]
            for i in range(depth - 1, -1, -1):
                inp = hidden[i - 1][rows] if i > 0 else x[rows]
                if widening[i]:
                    grad_w[i].addmm_(inp.t(), g)
                else:
                    grad_w[i].addmm_(g.t(), inp)
                grad_b[i].add_(g.sum(0))
                if i > 0:
                    g = ctx.activation.backward(g.mm(weights[i]), inp)
                elif grad_x is not None:
                    torch.mm(g, weights[0], out=grad_x[rows])
        grads: list[torch.Tensor | None] = [grad_x, None, None]
        for i, wide in enumerate(widening):
            grads += [grad_w[i].t() if wide else grad_w[i], grad_b[i]]
        return tuple(grads)


def runs_blocked(x: torch.Tensor) -> bool:
    """Whether FusedMLP runs its blocked pass on ``x``: on the CPU, outside ``torch.compile``/``torch.export`` and
    ``vmap`` (elsewhere it runs layer by layer)."""
    return not (
        x.device.type != "cpu"
        or torch.compiler.is_compiling()
        or torch.compiler.is_exporting()
        or torch._C._functorch.is_batchedtensor(x)
    )


class FusedMLP(MLP):
    """TorchRL's ``MLP`` (same layers, same parameters and state dict) computed as one blocked pass on CPU.

    Needs ``nn.Linear`` layers with biases and a ReLU or tanh activation between them. Results equal the
    layer-by-layer ones up to float rounding order (the weight gradients are summed block by block). Off the
    CPU, under ``torch.compile``/``torch.export`` or ``vmap`` (per-agent networks) it runs layer by layer.
    ``use_kernel=False`` runs the Python blocked pass even where the compiled one (:func:`fused_kernel`) builds.
    Weight gradients are summed per thread in thread order: deterministic for a given thread count.

    Example::

        net = FusedMLP(in_features=10, out_features=9, num_cells=[256, 256], activation_class=nn.ReLU)
        net(torch.randn(20_000, 10)).sum().backward()   # the gradients MLP would give
    """

    def __init__(self, *args: Any, use_kernel: bool = True, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        layers = list(self)
        linears, activations = layers[0::2], layers[1::2]
        kinds = {type(a) for a in activations}
        if (
            len(layers) % 2 != 1
            or any(type(lin) is not nn.Linear or lin.bias is None for lin in linears)
            or len(kinds) > 1
            or not kinds <= FUSED_ACTIVATIONS.keys()
        ):
            allowed = sorted(activation.name for activation in FUSED_ACTIVATIONS.values())
            got = sorted({type(layer).__name__ for layer in activations}) or ["none"]
            raise ValueError(
                f"model.linear='fused' needs biased linear layers and one activation of {allowed} (got {got})"
            )
        self._linears = linears
        self._activation = FUSED_ACTIVATIONS[kinds.pop() if kinds else nn.ReLU]  # one layer: no activation runs
        self.use_kernel = use_kernel
        if use_kernel:  # built with the model, so a first build's minute is spent before any work starts
            fused_kernel()

    @property
    def kernel(self) -> Any | None:
        """The compiled pass (:func:`fused_kernel`) this net runs, or ``None``: the Python blocked pass."""
        return fused_kernel() if self.use_kernel else None

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        x = torch.cat(inputs, -1) if len(inputs) > 1 else inputs[0]
        if not runs_blocked(x):
            return super().forward(x)
        return self.blocked(x, [lin.weight for lin in self._linears], [lin.bias for lin in self._linears])

    def blocked(self, x: torch.Tensor, weights: list[torch.Tensor], biases: list[torch.Tensor]) -> torch.Tensor:
        """This net's blocked pass over ``x`` (where :func:`runs_blocked`) with these layer parameters."""
        flat = x.reshape(-1, x.shape[-1]).contiguous()
        # Under a Python dispatch mode (a FLOP counter, fake tensors) every product must reach the mode: the
        # compiled pass's products on its pool threads would not, so the Python pass runs.
        python_mode = torch.utils._python_dispatch._get_current_dispatch_mode() is not None
        kernel = self.kernel if flat.dtype in KERNEL_DTYPES and not python_mode else None
        if torch.is_grad_enabled():
            params = [p for pair in zip(weights, biases, strict=True) for p in pair]
            out = _FusedMLPFunction.apply(flat, self._activation, kernel, *params)
        elif kernel is not None:
            out = kernel.forward(flat, weights, biases, self._activation.name, BLOCK_ROWS)[-1]
        else:
            out = _blocked_forward(flat, self._activation.forward, weights, biases)[-1]
        return out.view(*x.shape[:-1], out.shape[-1])


class FusedMultiAgentMLP(MultiAgentMLP):
    """TorchRL's ``MultiAgentMLP`` whose network is a :class:`FusedMLP` (``model.linear=fused``).

    Example::

        net = FusedMultiAgentMLP(n_agent_inputs=10, n_agent_outputs=9, n_agents=50, centralized=False,
                                 share_params=True, num_cells=[256, 256], activation_class=nn.ReLU)
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        # the keys of the shared parameters (``self.params``) by layer: "0.weight", "0.bias", "2.weight", ...
        self._layer_keys = [name for name, module in self._empty_net.named_children() if isinstance(module, nn.Linear)]

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        x = inputs[0]
        if not (self.share_params and len(inputs) == 1 and runs_blocked(x) and x.dim() >= 2):
            return super().forward(*inputs)
        # One shared net: its blocked pass takes the parameters themselves, where TorchRL's forward first swaps
        # them into an empty copy of the net and back (``to_module``: 0.1-0.2 ms a call, several a PPO step).
        agent_dim = self.agent_dim % x.dim()
        x = self._pre_forward_check(x)
        params = self.params
        out = self._empty_net.blocked(
            x, [params[key, "weight"] for key in self._layer_keys], [params[key, "bias"] for key in self._layer_keys]
        )
        if self.centralized:  # every agent gets the one value of all agents' observations, as TorchRL's forward
            out = out.unsqueeze(agent_dim)
            out = out.expand(*out.shape[:agent_dim], self.n_agents, *out.shape[agent_dim + 1 :])
        return out

    def _build_single_net(self, *, device, **kwargs):
        n_inputs = self.n_agent_inputs
        if self.centralized and n_inputs is not None:
            n_inputs = n_inputs * self.n_agents
        return FusedMLP(
            in_features=n_inputs,
            out_features=self.n_agent_outputs,
            depth=self.depth,
            num_cells=self.num_cells,
            activation_class=self.activation_class,
            device=device,
            **kwargs,
        )


def dueling_q_values(out: torch.Tensor) -> torch.Tensor:
    """Q-values from ``out = [advantages..., value]`` (last dim ``n_actions + 1``): ``V + A - mean(A)``."""
    advantages, value = out[..., :-1], out[..., -1:]
    return value + (advantages - advantages.mean(dim=-1, keepdim=True))


class DuelingHead(nn.Module):
    """The dueling architecture's aggregation (Wang et al., 2016): the network's last layer gives a state value and
    one advantage per action, and ``Q = V + A - mean(A)``. Where the value of a state varies far more than the
    actions' differences (a distance reward summed over the horizon against a one-step move), the advantages get
    a stream of their own instead of every output fitting the large value to the same relative precision.

    Example::

        q = DuelingHead()(torch.randn(4, 50, 9 + 1))   # [4, 50, 9] Q-values
    """

    def forward(self, out: torch.Tensor) -> torch.Tensor:
        return dueling_q_values(out)
