"""Tables on uniform grids and their JAX interpolation.

Every component map is resampled once, at load time, onto a uniform grid so that interpolation
inside the jitted step is index arithmetic (no search). Lookups outside the grid are clamped to
its edge; the callers check operating limits themselves and flag what is outside them.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from scipy.interpolate import RegularGridInterpolator


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Table1D:
    """y(x) sampled at x = x0 + i * dx, i = 0..n-1; linear interpolation, clamped at the ends."""

    x0: float
    dx: float
    values: jax.Array

    def __call__(self, x):
        n = self.values.shape[0]
        u = jnp.clip((x - self.x0) / self.dx, 0.0, n - 1.0)
        i = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, n - 2)
        w = u - i
        return self.values[i] * (1.0 - w) + self.values[i + 1] * w

    @property
    def x(self) -> np.ndarray:
        """The grid points [unit of x]."""
        return float(self.x0) + float(self.dx) * np.arange(self.values.shape[0])

    @classmethod
    def resample(cls, x, y, x0: float, x1: float, n: int) -> "Table1D":
        """Linear resampling of the points (x, y) (x increasing) onto n points over [x0, x1]."""
        grid = np.linspace(x0, x1, n)
        vals = np.interp(grid, np.asarray(x, float), np.asarray(y, float))
        return cls(float(x0), float((x1 - x0) / (n - 1)), jnp.asarray(vals, jnp.float32))


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Table2D:
    """z(x, y) on the uniform grid x0 + i dx, y0 + j dy; bilinear interpolation, clamped."""

    x0: float
    dx: float
    y0: float
    dy: float
    values: jax.Array  # shape (nx, ny)

    def __call__(self, x, y):
        nx, ny = self.values.shape
        u = jnp.clip((x - self.x0) / self.dx, 0.0, nx - 1.0)
        v = jnp.clip((y - self.y0) / self.dy, 0.0, ny - 1.0)
        i = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, nx - 2)
        j = jnp.clip(jnp.floor(v).astype(jnp.int32), 0, ny - 2)
        wu = u - i
        wv = v - j
        z = self.values
        return (
            z[i, j] * (1 - wu) * (1 - wv)
            + z[i + 1, j] * wu * (1 - wv)
            + z[i, j + 1] * (1 - wu) * wv
            + z[i + 1, j + 1] * wu * wv
        )

    @property
    def x(self) -> np.ndarray:
        return float(self.x0) + float(self.dx) * np.arange(self.values.shape[0])

    @property
    def y(self) -> np.ndarray:
        return float(self.y0) + float(self.dy) * np.arange(self.values.shape[1])

    @classmethod
    def resample(cls, x, y, z, x_range, y_range, shape) -> "Table2D":
        """Bilinear resampling of z on the rectilinear grid (x, y) onto a uniform grid.

        Points outside (x, y) are extrapolated by holding the edge values.
        """
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        gx = np.linspace(*x_range, shape[0])
        gy = np.linspace(*y_range, shape[1])
        f = RegularGridInterpolator((x, y), np.asarray(z, float), method="linear")
        px, py = np.meshgrid(np.clip(gx, x[0], x[-1]), np.clip(gy, y[0], y[-1]), indexing="ij")
        vals = f(np.stack([px, py], axis=-1))
        return cls(
            float(gx[0]), float(gx[1] - gx[0]), float(gy[0]), float(gy[1] - gy[0]),
            jnp.asarray(vals, jnp.float32),
        )
