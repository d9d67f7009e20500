"""The authors' learning-rate schedule: linear warm-up, then step decay."""

from __future__ import annotations

import math


def warmup_step_decay(
    step: int,
    total_steps: int,
    warmup_fraction: float = 0.05,
    warmup_start: float = 0.1,
    decay_every_fraction: float = 0.1,
    decay_factor: float = 0.5,
) -> float:
    r"""Learning-rate multiplier at optimiser step ``step`` of ``total_steps``.

    .. math::
        m(s) = \begin{cases}
        w_0 + (1 - w_0)\, s / s_w & s < s_w \\
        \gamma^{\lfloor (s - s_w) / s_d \rfloor} & \text{otherwise}
        \end{cases}

    with :math:`s_w` = ``warmup_fraction`` · total, :math:`s_d` = ``decay_every_fraction``
    · total (the authors: warm-up over 5 % from 0.1×, halve every 10 %).
    """
    if total_steps < 1:
        raise ValueError(f"`total_steps` must be >= 1, got {total_steps}")
    if not 0 <= warmup_fraction < 1 or not 0 < decay_every_fraction <= 1:
        raise ValueError(
            f"need 0 <= warmup_fraction < 1 and 0 < decay_every_fraction <= 1, got "
            f"{warmup_fraction}, {decay_every_fraction}"
        )
    warmup = round(warmup_fraction * total_steps)
    if step < warmup:
        return warmup_start + (1.0 - warmup_start) * step / warmup
    every = max(1, round(decay_every_fraction * total_steps))
    return float(decay_factor ** math.floor((step - warmup) / every))
