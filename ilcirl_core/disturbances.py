"""Disturbance and measurement model of Section 2.2 and Section 4.2 (Eqs. 8-9).

The plant's disturbance input deviates from the value the model assumes by
``d_k = d̄_k + v_k`` (Eq. 8): a repetitive part ``d̄`` (``disturbance.offset``, unknown to
the controller) that drifts from batch to batch as a random walk ``d̄_{k+1} = d̄_k + w_k``
(Eq. 9), plus within-batch white noise ``v_k``. Online measurements ``z = F x + m`` and lab
measurements ``y = C x(T_f) + n`` carry white noise. Every draw comes from the generator
passed in.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ilcirl_core.config import DisturbanceConfig
from ilcirl_core.plant import BatchPlant, FloatArray


class DisturbanceProcess:
    """Batch-by-batch generator of the disturbance trajectory ``d_k`` (Eqs. 8-9).

    Parameters
    ----------
    cfg
        Disturbance settings (offset, variances, random-walk options).
    steps
        Steps per batch ``N``.
    rng
        Source of every random draw.
    nd
        Disturbance dimension.
    """

    def __init__(
        self,
        cfg: DisturbanceConfig,
        steps: int,
        rng: np.random.Generator,
        nd: int = 1,
    ) -> None:
        self.cfg = cfg
        self.rng = rng
        self.d_bar0 = np.broadcast_to(np.asarray(cfg.offset, float), (steps, nd)).copy()
        self.d_bar = self.d_bar0.copy()
        self.sigma_v = np.sqrt(np.broadcast_to(cfg.variance("v"), (nd,)))
        self.sigma_w = np.sqrt(np.broadcast_to(cfg.variance("w"), (nd,)))

    def next_batch(self) -> FloatArray:
        """Disturbance of the coming batch, ``d_k = d̄_k + v_k`` (Eq. 8), shape ``(N, n_d)``.

        Advances the repetitive part by one step of the random walk (Eq. 9) afterwards.
        """
        v = self.sigma_v * self.rng.standard_normal(self.d_bar.shape)
        d = self.d_bar + v
        if self.cfg.random_walk:
            if self.cfg.random_walk_shape == "per_step":
                w = self.sigma_w * self.rng.standard_normal(self.d_bar.shape)
            else:
                w = np.broadcast_to(
                    self.sigma_w * self.rng.standard_normal(self.sigma_w.shape), self.d_bar.shape
                )
            self.d_bar = self.d_bar + w  # Eq. 9
            if self.cfg.random_walk_bound is not None:
                b = self.cfg.random_walk_bound
                self.d_bar = self.d_bar0 + np.clip(self.d_bar - self.d_bar0, -b, b)
        return d


@dataclass(frozen=True, eq=False)
class Sensor:
    """One measurement of Eq. 1 with its white noise: ``x[idx] + σ·ε``, ``ε ~ N(0, I)``.

    The measured entries and the noise's standard deviations are fixed by the plant and the
    disturbance settings; build them once (:meth:`online`, :meth:`lab`) and :meth:`measure`
    every step.

    Attributes
    ----------
    idx
        The measured entries of ``x`` (``F`` or ``C`` of Eq. 1 selects them).
    sigma
        Standard deviation of the noise per measured entry.
    """

    idx: np.ndarray
    sigma: FloatArray

    @classmethod
    def online(cls, plant: BatchPlant, cfg: DisturbanceConfig) -> Sensor:
        """The online measurement ``z(t) = F x(t) + m(t)``."""
        return cls._of(plant.online_outputs, cfg.variance("m"))

    @classmethod
    def lab(cls, plant: BatchPlant, cfg: DisturbanceConfig) -> Sensor:
        """The lab measurement at batch end ``y = C x(T_f) + n``."""
        return cls._of(plant.quality_outputs, cfg.variance("n"))

    @classmethod
    def _of(cls, outputs: tuple[int, ...], variance: Any) -> Sensor:
        idx = np.asarray(list(outputs), dtype=np.intp)
        return cls(idx, np.sqrt(np.broadcast_to(variance, (len(idx),))))

    def reading(self, x: FloatArray, eps: FloatArray) -> FloatArray:
        """The measurement of ``x`` with the standard-normal noise ``eps``, absolute units."""
        return np.asarray(x)[self.idx] + self.sigma * eps

    def measure(self, x: FloatArray, rng: np.random.Generator) -> FloatArray:
        """The measurement of ``x``, absolute units (one draw of ``len(idx)`` normals)."""
        return self.reading(x, rng.standard_normal(len(self.idx)))


def measure_online(
    x: FloatArray, plant: BatchPlant, cfg: DisturbanceConfig, rng: np.random.Generator
) -> FloatArray:
    """Online measurement ``z(t) = F x(t) + m(t)`` (Eq. 1), absolute units."""
    return Sensor.online(plant, cfg).measure(x, rng)


def measure_lab(
    x_final: FloatArray, plant: BatchPlant, cfg: DisturbanceConfig, rng: np.random.Generator
) -> FloatArray:
    """Lab measurement at batch end ``y = C x(T_f) + n`` (Eq. 1), absolute units."""
    return Sensor.lab(plant, cfg).measure(x_final, rng)
