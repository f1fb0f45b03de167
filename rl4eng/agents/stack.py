"""Independent copies of a network trained side by side: parameters stacked, one call for all.

:class:`Stacked` holds the parameters and buffers of ``n`` copies of one architecture stacked
along a leading dimension (tensordict's :meth:`TensorDict.from_modules`) and calls the
architecture once for all of them with :func:`torch.vmap`: an input of shape ``(n, ...)`` gives
copy ``i`` the slice ``i``. The copies stay independent: each loss term reads its own slice, so
the gradient of copy ``i`` is the gradient it would have alone, and elementwise optimisers (Adam)
update each slice as they would the copy alone. What is not elementwise is done per copy here:
:func:`clip_grad_norm_per_copy` clips each copy's gradient norm; :func:`split_optimizer_state` and
:func:`stack_optimizer_states` move an optimiser's state between the stack and the copies (a
checkpoint per seed, read back by one run or by a stack).

An input may also be flat, ``(n * k, ...)`` with copy ``i``'s rows the ``i``-th ``k`` (one env
of ``n * k`` plants). Used by ``seeds=[...]`` (:mod:`rl4eng.run.stacked`). Where a step's cost
is per call (small minibatches, a GPU), ``n`` copies in one call cost little more than one; at
the shipped agents' minibatches on a CPU the arithmetic dominates and ``n`` copies cost about
``n`` times one (docs/results/speed.md, the seeds rows).
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDict
from torch import nn

__all__ = [
    "Stacked",
    "clip_grad_norm_per_copy",
    "load_copies_optimizers",
    "optimizer_slots",
    "shared_reward_scaling",
    "split_buffer_state",
    "split_optimizer_state",
    "stack_buffer_states",
    "stack_optimizer_states",
]


class Stacked(nn.Module):
    """``len(modules)`` copies of one architecture, called at once on inputs of leading size n.

    Args:
        modules: the copies (one architecture, each with its own parameters and buffers: built
            under its own seed). They are not modified; :meth:`copy_into` writes the stack's
            values back into them.
    """

    def __init__(self, modules: Sequence[nn.Module]) -> None:
        super().__init__()
        self.n = len(modules)
        stacked = TensorDict.from_modules(*modules).flatten_keys(".")
        self.names = list(stacked.keys())
        parameters = {name for name, _ in modules[0].named_parameters()}
        for index, name in enumerate(self.names):
            value = stacked[name].detach().clone()
            if name in parameters:
                self.register_parameter(f"p{index}", nn.Parameter(value))
            else:
                self.register_buffer(f"b{index}", value)
        self._slot = {
            name: (f"p{i}" if name in parameters else f"b{i}") for i, name in enumerate(self.names)
        }
        self._names_of = {slot: name for name, slot in self._slot.items()}
        # The architecture without values of its own (kept out of this module's parameters).
        base = copy.deepcopy(modules[0]).to("meta")
        self.__dict__["_base"] = base
        self._call = torch.vmap(self._one, in_dims=(0, 0), randomness="different")

    def name_of(self, slot: str) -> str:
        """The copies' name of the stack's parameter or buffer ``slot`` (``p0`` -> ``0.weight``)."""
        return self._names_of[slot]

    def stacked(self, name: str) -> torch.Tensor:
        """The stacked tensor of the copies' ``name`` (a key of ``named_parameters``/buffers)."""
        return getattr(self, self._slot[name])

    def _values(self) -> TensorDict:
        values = {name: self.stacked(name) for name in self.names}
        return TensorDict(values, batch_size=[self.n]).unflatten_keys(".")

    def _one(self, values: TensorDict, x: torch.Tensor):
        with values.to_module(self._base):
            return self._base(x)

    def forward(self, x: torch.Tensor):
        """Copy ``i`` on ``x[i]`` for each ``i``; outputs keep the leading dimension n.

        An input whose leading size is ``k * n`` (the plants of one env, copy-major: copy ``i``'s
        are the ``i``-th ``k``) is read as ``(n, k, ...)``, and the outputs are flat again.
        """
        if x.shape[0] == self.n:
            return self._call(self._values(), x)
        out = self._call(self._values(), x.unflatten(0, (self.n, -1)))
        if isinstance(out, tuple):
            return tuple(o.flatten(0, 1) for o in out)
        return out.flatten(0, 1)

    @torch.no_grad()
    def copy_into(self, modules: Sequence[nn.Module]) -> None:
        """Write each copy's current values into ``modules`` (the originals, same order)."""
        for i, module in enumerate(modules):
            own = dict(module.named_parameters()) | dict(module.named_buffers())
            for name in self.names:
                own[name].copy_(self.stacked(name)[i])


def clip_grad_norm_per_copy(stacks: Sequence[Stacked], max_norm: float) -> torch.Tensor:
    """``torch.nn.utils.clip_grad_norm_`` for each copy of ``stacks`` on its own gradients.

    The norm of copy ``i`` is over the slices ``i`` of every stacked parameter's gradient; each
    copy's slices are scaled by ``min(1, max_norm / (norm + 1e-6))`` as the function does for one
    network. Returns the ``n`` norms.
    """
    grads = [p.grad for s in stacks for p in s.parameters() if p.grad is not None]
    n = grads[0].shape[0]
    squares = torch.stack([g.reshape(n, -1).pow(2).sum(1) for g in grads]).sum(0)
    norms = squares.sqrt()
    factor = (max_norm / (norms + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.mul_(factor.view(n, *([1] * (g.dim() - 1))))
    return norms


def split_buffer_state(state: dict[str, Any], i: int) -> dict[str, Any]:
    """Copy ``i``'s replay buffer from a stacked buffer's ``state_dict`` (TorchRL's
    ``TensorDictReplayBuffer`` over a ``LazyTensorStorage`` whose items are ``(copies,)``): the
    storage's tensors sliced ``[:, i]`` (and its recorded batch shape with them), the counters
    kept."""
    return _with_storage(state, lambda t: t[:, i].clone(), lambda shape: shape[:1] + shape[2:])


def stack_buffer_states(states: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Inverse of :func:`split_buffer_state`: the copies' buffers side by side."""
    first = states[0]
    for other in states[1:]:
        if other["_storage"].get("_len") != first["_storage"].get("_len"):
            raise ValueError("the copies' replay buffers hold different numbers of transitions")
    tensors = [s["_storage"]["_storage"] for s in states]
    n = len(states)
    by_key = {key: torch.stack([t[key] for t in tensors], dim=1) for key in tensors[0]}
    return _with_storage(first, None, lambda shape: shape[:1] + (n,) + shape[1:], by_key)


def _with_storage(state, tensor_fn, shape_fn, replaced=None):
    """``state`` with its storage's tensors mapped (or ``replaced`` by key) and the batch shapes
    its tensordict state records (``_metadata``) mapped."""
    out = copy.copy(state)
    out["_storage"] = storage = dict(state["_storage"])
    old = storage["_storage"]
    if old is None:
        return out
    new = type(old)((k, replaced[k] if replaced else tensor_fn(v)) for k, v in old.items())
    metadata = getattr(old, "_metadata", None)
    if metadata is not None:
        new._metadata = {
            prefix: {**entry, "batch_size": torch.Size(shape_fn(tuple(entry["batch_size"])))}
            if "batch_size" in entry
            else entry
            for prefix, entry in metadata.items()
        }
    storage["_storage"] = new
    return out


def split_optimizer_state(state: dict[str, Any], i: int) -> dict[str, Any]:
    """Copy ``i``'s part of a stacked optimiser's ``state_dict`` (tensors of leading size n are
    sliced; scalars, such as Adam's step count, are kept)."""

    def part(value):
        if isinstance(value, torch.Tensor) and value.dim() > 0:
            return value[i].clone()
        return value.clone() if isinstance(value, torch.Tensor) else value

    return {
        "state": {k: {n: part(v) for n, v in s.items()} for k, s in state["state"].items()},
        "param_groups": copy.deepcopy(state["param_groups"]),
    }


def stack_optimizer_states(states: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Inverse of :func:`split_optimizer_state`: the copies' ``state_dict`` s stacked.

    The copies must be at the same step (a scalar that differs is refused).
    """
    first = states[0]
    stacked: dict[Any, dict[str, Any]] = {}
    for key, entry in first["state"].items():
        stacked[key] = {}
        for name, value in entry.items():
            values = [s["state"][key][name] for s in states]
            if isinstance(value, torch.Tensor) and value.dim() > 0:
                stacked[key][name] = torch.stack(values)
            else:
                if any(not torch.equal(torch.as_tensor(v), torch.as_tensor(value)) for v in values):
                    raise ValueError(f"the copies' optimiser {name!r} differ: {values}")
                stacked[key][name] = value
    return {"state": stacked, "param_groups": copy.deepcopy(first["param_groups"])}


def shared_reward_scaling(agents: Sequence[Any]) -> Any:
    """The copies' one reward scaling (TorchRL's ``RewardScaling`` or ``None``): a stack scales
    every copy's rewards alike, so copies calibrated to different scales are refused."""
    scales = {None if a.reward_scaling is None else a.reward_scaling.scale.item() for a in agents}
    if len(scales) > 1:
        raise ValueError(f"the copies' reward scales differ ({sorted(map(str, scales))})")
    return agents[0].reward_scaling


def optimizer_slots(
    optimizer: torch.optim.Optimizer, networks: Mapping[str, nn.Module]
) -> list[tuple[str, str]]:
    """Each parameter of one copy's ``optimizer``, in its order, as ``(key of its network in
    networks, its name there)``: the stack's optimiser takes the stacked parameters in this order,
    so that its state splits into, and stacks from, the copies' optimisers slot by slot."""
    names = {id(p): (key, n) for key, net in networks.items() for n, p in net.named_parameters()}
    return [names[id(p)] for group in optimizer.param_groups for p in group["params"]]


def load_copies_optimizers(optimizer: torch.optim.Optimizer, agents: Sequence[Any]) -> None:
    """The copies' optimiser states (their Adam moments, once they have trained: a resume),
    stacked into the stack's ``optimizer``; fresh copies leave it fresh."""
    states = [a.optimizer.state_dict() for a in agents]
    if any(s["state"] for s in states):
        optimizer.load_state_dict(stack_optimizer_states(states))
