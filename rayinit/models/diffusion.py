"""DDPM on rays: the noise schedule, forward noising and the deterministic samplers.

Schedule: linear betas from 1e-4 to 0.2 over T = 100 steps (0-based t = 0..T-1, t = T-1 noisiest),
x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps. The network predicts x0 (or eps, for checkpoints
trained that way: converted to x0 here). Samplers take ``denoise(x_t, t) -> x0`` and return the x0
prediction made at the early-stop step ``stop_t`` (0-based; default 29 = the reference demo's
"x0 at T = 30", its 71st of 100 network calls).

- ``ddpm_sample``: every step t = T-1 .. stop_t; x_{t-1} = DDPM posterior mean
  sqrt(abar_{t-1}) beta_t / (1 - abar_t) x0 + sqrt(alpha_t) (1 - abar_{t-1}) / (1 - abar_t) x_t,
  with no added noise (the reference's ``rescale_noise="zero"``), then clipped to [-5, 5].
- ``ddim_sample``: ``steps`` evenly spaced steps from T-1 down to stop_t (DDIM, eta = 0).

Before each update the x0 prediction is projected onto valid Pluecker rays (unit direction, moment
orthogonal to it), as the reference does for x0 models. Only the initial x_T draws from the generator.
An optional ``guide(x0, t) -> x0`` (e.g. match guidance, ``rayinit.guidance``) is applied to every
projected x0 prediction; sampling continues from (and returns) the guided x0.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

Denoiser = Callable[[Tensor, int], Tensor]
Guide = Callable[[Tensor, int], Tensor]  # (projected x0 prediction, t) -> guided x0 of the same shape


class NoiseScheduler(nn.Module):
    """Linear-beta DDPM schedule; buffers ``betas``, ``alphas``, ``alphas_cumprod`` (T,)."""

    def __init__(self, max_timesteps: int = 100, beta_start: float = 1e-4, beta_end: float = 0.2) -> None:
        super().__init__()
        self.max_timesteps = max_timesteps
        betas = torch.linspace(beta_start, beta_end, max_timesteps, dtype=torch.float32)
        self.register_buffer("betas", betas)
        self.register_buffer("alphas", 1.0 - betas)
        self.register_buffer("alphas_cumprod", torch.cumprod(1.0 - betas, dim=0))

    def abar(self, t: Tensor | int) -> Tensor:
        return self.alphas_cumprod[t]

    def q_sample(self, x0: Tensor, t: Tensor, noise: Tensor) -> Tensor:
        """x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise, t (B,) per leading index of x0."""
        a = self.alphas_cumprod[t].reshape(-1, *([1] * (x0.ndim - 1)))
        return a.sqrt() * x0 + (1 - a).sqrt() * noise

    def x0_from_eps(self, x_t: Tensor, t: int, eps: Tensor) -> Tensor:
        a = self.alphas_cumprod[t]
        return (x_t - (1 - a).sqrt() * eps) / a.sqrt()

    def posterior_mean(self, x0: Tensor, x_t: Tensor, t: int) -> Tensor:
        """Mean of q(x_{t-1} | x_t, x0)."""
        a_t, ab_t, beta = self.alphas[t], self.alphas_cumprod[t], self.betas[t]
        ab_prev = self.alphas_cumprod[t - 1] if t > 0 else torch.ones_like(ab_t)
        return (ab_prev.sqrt() * beta / (1 - ab_t)) * x0 + (a_t.sqrt() * (1 - ab_prev) / (1 - ab_t)) * x_t


def project_rays(x: Tensor) -> Tensor:
    """(..., 6) -> unit directions and moments with the direction component removed."""
    d = torch.nn.functional.normalize(x[..., :3], dim=-1)
    m = x[..., 3:]
    return torch.cat([d, m - (d * m).sum(-1, keepdim=True) * d], dim=-1)


def _check_stop(schedule: NoiseScheduler, stop_t: int) -> None:
    if not 0 <= stop_t < schedule.max_timesteps:
        raise ValueError(f"stop_t must be in [0, {schedule.max_timesteps - 1}], got {stop_t}")


def predict_x0(denoise: Denoiser, x: Tensor, t: int, guide: Guide | None = None) -> Tensor:
    """The projected x0 prediction at step t, through ``guide`` when one is given."""
    x0 = project_rays(denoise(x, t))
    return x0 if guide is None else guide(x0, t)


def ddpm_sample(denoise: Denoiser, x_T: Tensor, schedule: NoiseScheduler, stop_t: int = 29,
                clip: float = 5.0, guide: Guide | None = None) -> Tensor:
    """Deterministic DDPM (posterior means, no noise) from x_T; returns the x0 prediction at stop_t."""
    _check_stop(schedule, stop_t)
    x = x_T
    for t in range(schedule.max_timesteps - 1, stop_t - 1, -1):
        x0 = predict_x0(denoise, x, t, guide)
        if t == stop_t:
            return x0
        x = schedule.posterior_mean(x0, x, t).clamp(-clip, clip)
    raise AssertionError("unreachable")


def ddim_timesteps(schedule: NoiseScheduler, steps: int, stop_t: int) -> list[int]:
    """``steps`` distinct timesteps from T-1 down to stop_t, evenly spaced, both ends included."""
    _check_stop(schedule, stop_t)
    top = schedule.max_timesteps - 1
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if steps == 1:
        return [top]  # a single step from pure noise: regression at T-1
    ts = torch.linspace(top, stop_t, steps).round().long().tolist()
    return sorted(set(ts), reverse=True)


def ddim_sample(denoise: Denoiser, x_T: Tensor, schedule: NoiseScheduler, steps: int = 10, stop_t: int = 29,
                clip: float = 5.0, guide: Guide | None = None) -> Tensor:
    """DDIM (eta = 0) over ``ddim_timesteps``; returns the x0 prediction at the last (stop_t) step.

    Between steps t > s: eps = (x_t - sqrt(abar_t) x0) / sqrt(1 - abar_t),
    x_s = sqrt(abar_s) x0 + sqrt(1 - abar_s) eps. One step is regression (the x0 prediction at T-1).
    """
    ts = ddim_timesteps(schedule, steps, stop_t)
    x = x_T
    for i, t in enumerate(ts):
        x0 = predict_x0(denoise, x, t, guide)
        if i == len(ts) - 1:
            return x0
        s = ts[i + 1]
        ab_t, ab_s = schedule.alphas_cumprod[t], schedule.alphas_cumprod[s]
        eps = (x - ab_t.sqrt() * x0) / (1 - ab_t).sqrt()
        x = (ab_s.sqrt() * x0 + (1 - ab_s).sqrt() * eps).clamp(-clip, clip)
    raise AssertionError("unreachable")
