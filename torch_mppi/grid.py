"""Values tabulated on a regular 2-D or 3-D node grid, looked up by (bi/tri)linear interpolation
in one ``grid_sample`` call: the lookup shared by the ESDF layers and the cost-to-go."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["LookupGrid", "grid_values"]


class LookupGrid:
    """Values on a regular 2-D or 3-D node grid ``values ([D,] H, W)`` (layout ``([z,] y, x)``)
    spanning ``lo..hi``, looked up by (bi/tri)linear interpolation with one ``grid_sample``
    call; outside the grid the border value is used."""

    def __init__(self, values: Tensor, lo, hi):
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        self.lo, self.hi, self.shape = lo, hi, tuple(reversed(values.shape))
        self.grid = values.reshape(1, 1, *values.shape).to(torch.float32).contiguous()
        scale = 2.0 / (hi - lo)
        self._scale = torch.tensor(scale, dtype=torch.float32)
        self._offset = torch.tensor(-1.0 - lo * scale, dtype=torch.float32)

    def to(self, dtype=None, device=None) -> LookupGrid:
        g = object.__new__(LookupGrid)
        g.__dict__.update(self.__dict__)
        g.grid = self.grid.to(dtype=dtype, device=device)
        g._scale = self._scale.to(dtype=dtype, device=device)
        g._offset = self._offset.to(dtype=dtype, device=device)
        return g

    def at_coords(self, g: Tensor) -> Tensor:
        """Values ``(K, N)`` at normalised grid coordinates ``g (K, N, dim)`` (``offset + scale * p``)."""
        return grid_values(self.grid, g)

    def __call__(self, points: Tensor) -> Tensor:
        """``points (M, dim)`` -> values ``(M,)``."""
        dim = len(self.shape)
        g = torch.addcmul(self._offset, points.reshape((1,) * dim + (-1, dim)), self._scale)
        return F.grid_sample(self.grid, g, mode="bilinear", padding_mode="border", align_corners=True).reshape(-1)


def grid_values(grid: Tensor, g: Tensor) -> Tensor:
    """Bilinear / trilinear values ``(K, N)`` of a ``grid_sample`` table ``grid (1, 1, [D,] H, W)``
    at normalised coordinates ``g (K, N, dim)`` (border padding, corners aligned): the one lookup
    of the planner's time-major hot path (:mod:`torch_mppi.samples`)."""
    K, N, dim = g.shape
    g = g.view((1,) * (dim - 1) + (K, N, dim))
    return F.grid_sample(grid, g, mode="bilinear", padding_mode="border", align_corners=True).view(K, N)
