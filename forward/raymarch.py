"""Camera-ray marching through a voxel grid with the exact segment integral.

Each camera ray is clipped to the grid box (and, for metaballs, to the hull of the balls it crosses),
cut into segments of at most ``step`` km, and every segment is given the extinction and source
sampled at its midpoint. For piecewise-constant extinction sigma and source J on a segment of length
ds the in-scattered radiance is exactly ``T_before * (1 - exp(-sigma ds)) * J``: no division by sigma,
so it is finite (and differentiable) at sigma = 0.

Only the samples that exist are evaluated: the ragged list of (ray, segment) pairs is built with
``repeat_interleave`` and the compositing cumsum runs on a padded (rays, max_segments) array.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from forward.grid import GridSpec
from forward.types import Float, Int, PerRay, Rays, Tensor

#: one value per ray-march segment, (S,)
PerSegment = Float[Tensor, " S"]


def ray_box_interval(origins: Rays, directions: Rays, spec: GridSpec) -> tuple[PerRay, PerRay]:
    """Slab test: (t_near, t_far) (km, t_near >= 0, each (R,)) of rays (R, 3) with the grid box; empty when
    t_far <= t_near. No gradient (the bounds do not depend on scene parameters)."""
    with torch.no_grad():
        lo = torch.tensor(spec.lower, dtype=origins.dtype, device=origins.device)
        hi = torch.tensor(spec.upper, dtype=origins.dtype, device=origins.device)
        inv = 1.0 / torch.where(directions.abs() < 1e-12, torch.full_like(directions, 1e-12), directions)
        t0 = (lo - origins) * inv
        t1 = (hi - origins) * inv
        t_near = torch.minimum(t0, t1).max(-1).values.clamp_min(0.0)
        t_far = torch.maximum(t0, t1).min(-1).values
    return t_near, torch.maximum(t_far, t_near)


@dataclass
class RaySamples:
    """The ragged set of segment midpoints along all rays."""

    ray_index: Int[Tensor, " S"]  # which ray
    slot: Int[Tensor, " S"]  # segment number along its ray
    t_mid: PerSegment  # km from the ray origin
    length: PerSegment  # km
    points: Float[Tensor, "S 3"]  # world midpoints (km)
    num_rays: int  # R
    max_slots: int  # the most segments on one ray


def ray_samples(origins: Rays, directions: Rays, t_near: PerRay, t_far: PerRay,
                step: float, bytes_per_segment: float = 0.0) -> RaySamples:
    """Cut each ray's [t_near, t_far] (km, (R,)) into ceil(length / step) equal segments (<= step km
    each) along rays (R, 3).

    ``bytes_per_segment`` > 0: the segment count is checked against the memory budget
    (``forward.budget``) before anything of that size is allocated."""
    with torch.no_grad():
        span = (t_far - t_near).clamp_min(0.0)
        count_f = torch.ceil(span.double() / float(step))
        if bytes_per_segment > 0:
            from forward.budget import check_memory

            total = float(count_f.sum())
            check_memory(total * bytes_per_segment,
                         f"the ray march ({total:.3g} segments of {step:.3g} km)",
                         "raise render.step_voxels or lower the image size")
        counts = count_f.long()
        counts = torch.where(span > 1e-9, counts.clamp_min(1), torch.zeros_like(counts))
        num_rays = origins.shape[0]
        ray_index = torch.repeat_interleave(torch.arange(num_rays, device=origins.device), counts)
        starts = torch.cumsum(counts, 0) - counts
        slot = torch.arange(ray_index.numel(), device=origins.device) - starts[ray_index]
        seg = span[ray_index] / counts[ray_index].clamp_min(1).to(span.dtype)
        t_mid = t_near[ray_index] + (slot.to(span.dtype) + 0.5) * seg
        max_slots = int(counts.max()) if num_rays else 0
    points = origins[ray_index] + t_mid[:, None] * directions[ray_index]
    return RaySamples(ray_index, slot, t_mid, seg, points, num_rays, max_slots)


def optical_depth_before(samples: RaySamples, optical_thickness: PerSegment) -> tuple[PerSegment, Float[Tensor, " R"]]:
    """Per segment (S,) the optical depth from its ray's start to the segment's start, and per ray
    (R,) the total optical depth, for segment optical thicknesses (S,)."""
    R, M = samples.num_rays, max(samples.max_slots, 1)
    dense = optical_thickness.new_zeros(R, M).index_put((samples.ray_index, samples.slot), optical_thickness)
    before = torch.cumsum(dense, 1) - dense
    return before[samples.ray_index, samples.slot], dense.sum(1)


def composite(samples: RaySamples, optical_thickness: PerSegment,
              source: Float[Tensor, "S C"]) -> tuple[Float[Tensor, "R C"], Float[Tensor, " R"], PerSegment]:
    """Front-to-back compositing of segments.

    Args:
        samples: the ragged samples.
        optical_thickness: (S,) sigma * ds of each segment.
        source: (S, C) source radiance J of each segment (radiance units).
    Returns:
        radiance (R, C) = sum T_before (1 - exp(-dtau)) J, transmittance (R,), and the per-segment
        weights T_before (1 - exp(-dtau)) (S,) for AOVs such as depth.
    """
    tau_before, tau_total = optical_depth_before(samples, optical_thickness)
    weight = torch.exp(-tau_before) * (-torch.expm1(-optical_thickness))
    radiance = source.new_zeros(samples.num_rays, source.shape[1]).index_add(0, samples.ray_index, weight[:, None] * source)
    transmittance = torch.exp(-tau_total)
    return radiance, transmittance, weight
