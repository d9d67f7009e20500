"""Base class of the per-view feature transforms."""

from __future__ import annotations

import copy
from abc import abstractmethod
from typing import Any

import torch
from torch import Tensor, nn
from torch_geometric.data import Data
from torch_geometric.transforms import BaseTransform

from sir_pyg.compile_fallback import CompileGaveUpError, FallbackCompiled, compile_attempts, on_cpu
from sir_pyg.data.transforms.extract_instances import Views
from sir_pyg.data.transforms.view_nodes import ViewNodes


class ViewTransform(BaseTransform):
    """A transform applied to every view of a sample (``dict`` camera → :class:`ViewNodes`;
    a :class:`~torch_geometric.data.Data` per view works too).

    Subclasses implement :meth:`transform_view`, which receives a shallow copy of the
    view (assigning new fields never touches the caller's data) and returns it.
    """

    #: Fields a subclass needs from :class:`~sir_pyg.data.transforms.ExtractInstances`.
    requires: tuple[str, ...] = ("mask",)

    def _copies(self, data: Views) -> Views:
        """Shallow copies of the views, after checking they carry :attr:`requires`."""
        if not isinstance(data, dict) or not all(
            isinstance(v, (ViewNodes, Data)) for v in data.values()
        ):
            raise TypeError(
                f"{self.__class__.__name__} expects the per-view dict made by ExtractInstances, "
                f"got {type(data).__name__}"
            )
        out: Views = {}
        for cam, view in data.items():
            missing = [key for key in self.requires if key not in view]
            if missing:
                raise ValueError(
                    f"{self.__class__.__name__}: view {cam!r} lacks {missing}; run "
                    f"ExtractInstances first and keep it before the graph builder"
                )
            out[cam] = copy.copy(view)
        return out

    def forward(self, data: Views) -> Views:
        return {cam: self.transform_view(view, cam) for cam, view in self._copies(data).items()}

    def forward_many(self, samples: list[Views]) -> list[Views]:
        """Apply to many samples (subclasses with an encoder batch across them)."""
        return [self(sample) for sample in samples]

    @abstractmethod
    def transform_view(self, view: ViewNodes, camera: str) -> ViewNodes:
        """Add this transform's fields to ``view`` (a shallow copy) and return it."""


class EncodedViewTransform(ViewTransform):
    """A view transform whose costly part is a frozen encoder over stacked per-node inputs.

    Subclasses implement :meth:`inputs` (per view: the encoder inputs of its nodes, and any
    cheap fields on the view copy) and name the output field in :attr:`field`.
    :meth:`forward_many` stacks the inputs of every view of many samples and runs the
    encoder in chunks of :attr:`batch_size`, so encoders run batched over all nodes of many
    frames; :meth:`forward` (one sample) runs one encoder call over all of its views.
    """

    field: str = ""
    encoder: nn.Module | None = None
    batch_size: int = 512

    @abstractmethod
    def inputs(self, view: ViewNodes, camera: str) -> Tensor:
        """Encoder inputs ``[N, ...]`` of the view's nodes (may set cheap fields on ``view``)."""

    def inputs_many(self, views: list[tuple[ViewNodes, str]]) -> list[Tensor]:
        """:meth:`inputs` of several ``(view, camera)`` pairs (a subclass may batch them)."""
        return [self.inputs(view, cam) for view, cam in views]

    @torch.no_grad()
    def _encode(self, inputs: Tensor) -> Tensor:
        if self.encoder is None:
            raise ValueError(f"{self.__class__.__name__} has no encoder to compute `{self.field}`")
        dtype = _parameter_dtype(self.encoder)
        if inputs.size(0) == 0:
            probe = self.encoder(inputs.new_zeros(1, *inputs.shape[1:], dtype=dtype))
            return probe.new_zeros(0, probe.size(1)).float()
        compiled = self.__dict__.get("_compiled")
        if compiled is not None:
            return self._encode_compiled(compiled, inputs, dtype)
        parts = [self.encoder(chunk.to(dtype)).float() for chunk in inputs.split(self.batch_size)]
        return torch.cat(parts)

    #: Batch sizes of the compiled encoder are padded up to a multiple of this, so a few
    #: static-shape graphs cover every node count (each new size compiles once).
    compile_multiple: int = 8

    def compile_encoder(self, cpp_wrapper: bool | None = None, **options: Any) -> bool:
        """Compile the frozen encoder with :func:`torch.compile` (static shapes, Inductor
        ``freezing``: weights folded in as constants, fused convolutions) for the control
        step; returns whether there is an encoder to compile. Batches are padded to a
        multiple of :attr:`compile_multiple` rows (the padding is cut off again), so node
        counts from 1 to 8 share one compiled graph. If compiling fails, it is compiled
        again without the C++ wrapper (where that was tried), then the encoder runs
        eagerly, with a ``RuntimeWarning`` at each step. Only for frozen encoders that are
        not changed afterwards (inference copies).

        Args:
            cpp_wrapper (bool, optional): Try Inductor's C++ wrapper first. ``None``: on
                CPU with the Inductor backend and no ``mode``
                (:func:`~sir_pyg.compile_fallback.compile_attempts`). (default: ``None``)
            **options: passed to :func:`torch.compile` (``options`` replaces the
                ``freezing`` setting).
        """
        if self.encoder is None:
            return False
        base: dict[str, Any] = {"dynamic": False, "options": {"freezing": True}}
        attempts = compile_attempts(base, options, cpp_wrapper, on_cpu(self.encoder))
        self.__dict__["_compiled"] = FallbackCompiled(
            self.encoder, attempts, type(self).__name__, "encoder", "encoding eagerly"
        )
        return True

    def _encode_compiled(self, compiled: Any, inputs: Tensor, dtype: torch.dtype) -> Tensor:
        m = self.compile_multiple
        parts = []
        try:
            for chunk in inputs.split(self.batch_size):
                n = chunk.size(0)
                x = chunk.to(dtype)
                if n % m:
                    x = torch.cat([x, x.new_zeros(m - n % m, *x.shape[1:])])
                parts.append(compiled(x)[:n].float())
        except CompileGaveUpError:  # no working compiler here: run eagerly from now on
            self.__dict__["_compiled"] = None
            return self._encode(inputs)
        return torch.cat(parts)

    def transform_view(self, view: ViewNodes, camera: str) -> ViewNodes:
        view[self.field] = self._encode(self.inputs(view, camera))
        return view

    def forward(self, data: Views) -> Views:
        if self.encoder is None:  # nothing to batch
            return super().forward(data)
        # One encoder call over the nodes of every view (the control-step path).
        return self.forward_many([data])[0]

    def forward_many(self, samples: list[Views]) -> list[Views]:
        copies = [self._copies(sample) for sample in samples]
        stacked = self.inputs_many(
            [(view, cam) for sample in copies for cam, view in sample.items()]
        )
        if not stacked:
            return copies
        features = self._encode(torch.cat(stacked)).split([len(t) for t in stacked])
        it = iter(features)
        for sample in copies:
            for view in sample.values():
                view[self.field] = next(it)
        return copies


def _parameter_dtype(module: nn.Module) -> torch.dtype:
    """The floating dtype of ``module``'s parameters (inputs are cast to it), float32 for
    a parameter-free module."""
    for p in module.parameters():
        if p.is_floating_point():
            return p.dtype
    return torch.float32
