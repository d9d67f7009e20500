"""Action normalisation stored in the policy's state dict."""

from __future__ import annotations

import torch
from torch import Tensor, nn

NORMALIZATIONS = ("minmax", "meanstd", "identity")


class ActionNormalizer(nn.Module):
    r"""Maps actions to the range the action head learns in, and back.

    ``minmax`` (default, what diffusion heads expect):

    .. math::
        \hat{a} = 2\,\frac{a - a_{\min}}{a_{\max} - a_{\min}} - 1 \in [-1, 1]

    ``meanstd``: :math:`\hat{a} = (a - \mu) / \sigma`; ``identity``: unchanged. Dimensions
    whose range (or std) is below ``eps`` (e.g. an unused rotation) map to 0 and back to
    their constant value.

    The statistics are buffers, so they travel with ``state_dict()``; :attr:`fitted` is
    ``False`` until :meth:`set_stats` (or a loaded state dict) provides them, and
    normalising before that is an error.

    Args:
        action_dim (int): Action size ``Da``.
        mode (str, optional): ``minmax``, ``meanstd`` or ``identity``. (default: ``"minmax"``)
        eps (float, optional): Smallest range treated as non-constant. (default: ``1e-6``)

    Shapes:
        - **input:** :math:`(*, D_a)`
        - **output:** :math:`(*, D_a)`
    """

    center: Tensor
    scale: Tensor
    _fitted: Tensor

    def __init__(self, action_dim: int, mode: str = "minmax", eps: float = 1e-6) -> None:
        super().__init__()
        if mode not in NORMALIZATIONS:
            raise ValueError(f"normalization must be one of {NORMALIZATIONS}, got {mode!r}")
        if action_dim < 1:
            raise ValueError(f"`action_dim` must be >= 1, got {action_dim}")
        self.action_dim = action_dim
        self.mode = mode
        self.eps = eps
        self.register_buffer("center", torch.zeros(action_dim))
        self.register_buffer("scale", torch.ones(action_dim))
        self.register_buffer("_fitted", torch.tensor(mode == "identity"))

    @property
    def fitted(self) -> bool:
        return bool(self._fitted)

    def set_stats(
        self,
        mean: Tensor | None = None,
        std: Tensor | None = None,
        min: Tensor | None = None,
        max: Tensor | None = None,
    ) -> None:
        """Set the statistics (``min``/``max`` for ``minmax``, ``mean``/``std`` for
        ``meanstd``); each must be ``[Da]``."""
        if self.mode == "identity":
            return
        lo, hi = (min, max) if self.mode == "minmax" else (mean, std)
        names = ("min", "max") if self.mode == "minmax" else ("mean", "std")
        for name, value in zip(names, (lo, hi)):
            if value is None:
                raise ValueError(f"`{self.mode}` normalisation needs `{name}`")
            if value.shape != (self.action_dim,) or not torch.isfinite(value).all():
                raise ValueError(
                    f"action statistic `{name}` must be finite with shape ({self.action_dim},)"
                    f", got {tuple(value.shape)}"
                )
        assert lo is not None and hi is not None
        if self.mode == "minmax":
            center, half = (hi + lo) / 2, (hi - lo) / 2
        else:
            center, half = lo, hi
        self.center.copy_(center)
        self.scale.copy_(torch.where(half > self.eps, half, torch.zeros_like(half)))
        self._fitted.fill_(True)

    def _check(self, a: Tensor) -> None:
        if not self.fitted:
            raise RuntimeError(
                "the action normaliser has no statistics: call set_stats() (the Lightning "
                "module does it from the data module) or load a trained state dict"
            )
        if a.size(-1) != self.action_dim:
            raise ValueError(
                f"actions have {a.size(-1)} dimensions, the policy expects {self.action_dim}"
            )

    def normalize(self, a: Tensor) -> Tensor:
        self._check(a)
        safe = torch.where(self.scale > 0, self.scale, torch.ones_like(self.scale))
        out = (a - self.center) / safe
        return torch.where(self.scale > 0, out, torch.zeros_like(out))

    def unnormalize(self, a: Tensor) -> Tensor:
        self._check(a)
        return a * self.scale + self.center

    def extra_repr(self) -> str:
        return f"action_dim={self.action_dim}, mode={self.mode!r}, fitted={self.fitted}"
