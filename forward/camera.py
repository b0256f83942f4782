"""Pinhole camera. Pixel (0, 0) is the top-left of the image; image x grows to the right and image
y grows downward. World ``+z`` is up; the camera looks from ``position`` towards ``look_at``."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from forward.types import Float, Points, Tensor, Vector3


@dataclass
class PinholeCamera:
    """Pinhole camera (positions in km, field of view in degrees, size in pixels).

    ``position``, ``look_at`` and ``up`` are (3,) tensors; the rays are differentiable in
    ``position`` and ``look_at`` (a tensor with ``requires_grad`` there gives camera gradients).
    The rendered image is not exactly: ``forward.render`` samples each ray at discrete steps from
    its entry into the grid, so a float64 gradcheck of a render in the camera position fails even
    for single scattering; do not fit the camera by gradients without checking."""

    position: Vector3
    look_at: Vector3
    up: Vector3
    fov_y_deg: float
    width: int
    height: int

    def basis(self) -> tuple[Vector3, Vector3, Vector3]:
        """(right, true_up, forward) unit vectors (3,) of the camera frame."""
        forward = self.look_at - self.position
        forward = forward / forward.norm()
        right = torch.linalg.cross(forward, self.up)
        n = right.norm()
        if float(n) < 1e-8:
            raise ValueError("camera 'up' is parallel to the viewing direction; choose another up vector")
        right = right / n
        true_up = torch.linalg.cross(right, forward)
        return right, true_up, forward

    def generate_rays(self) -> tuple[Float[Tensor, "H W 3"], Float[Tensor, "H W 3"]]:
        """Rays through pixel centres: origins and unit directions, each (height, width, 3)."""
        right, up, forward = self.basis()
        dtype, device = self.position.dtype, self.position.device
        tan_half = math.tan(math.radians(self.fov_y_deg) / 2.0)
        aspect = self.width / self.height
        xs = ((torch.arange(self.width, dtype=dtype, device=device) + 0.5) / self.width * 2.0 - 1.0) * tan_half * aspect
        ys = (1.0 - (torch.arange(self.height, dtype=dtype, device=device) + 0.5) / self.height * 2.0) * tan_half
        d = forward + xs[None, :, None] * right + ys[:, None, None] * up
        d = d / d.norm(dim=-1, keepdim=True)
        o = self.position.expand_as(d)
        return o, d

    def project(self, points: Points) -> Float[Tensor, "*batch 2"]:
        """World points (..., 3) -> continuous pixel coordinates (..., 2) as (x, y), top-left origin."""
        right, up, forward = self.basis()
        rel = points - self.position
        z = (rel * forward).sum(-1)
        tan_half = math.tan(math.radians(self.fov_y_deg) / 2.0)
        aspect = self.width / self.height
        x = (rel * right).sum(-1) / z / (tan_half * aspect)
        y = (rel * up).sum(-1) / z / tan_half
        return torch.stack(((x + 1.0) / 2.0 * self.width, (1.0 - y) / 2.0 * self.height), -1)
