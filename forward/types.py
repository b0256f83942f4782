"""Shape-annotated tensor types of the public surface (jaxtyping, ``Float[Tensor, "H W 3"]``).

An annotation states the dtype kind (``Float``: any floating dtype; ``Int``; ``Bool``) and the shape;
the units stay in the docstrings. Within one call, a dimension name stands for one size everywhere it
appears (the origins and directions of one ray batch are both ``"R 3"``); ``*batch`` is any number of
leading dimensions, ``*#batch`` any shape that broadcasts against ``*batch``, ``...`` any shape.
Names used here: ``H W`` image rows, columns; ``nx ny nz`` voxels along x, y, z; ``R`` rays; ``S``
ray-march segments; ``B`` metaballs; ``K`` sky elements; ``Q`` quadrature nodes; ``L`` wavelengths.
A one-name shape is written with a leading space (``" R"``): jaxtyping ignores it, and it keeps
linters from reading the string as a forward reference to a variable ``R``.

For a static checker (mypy) every alias is just ``torch.Tensor``. Nothing in the package checks
shapes at run time (no import hook, no decorator: no cost); ``tests/test_shapes.py`` checks them by
wrapping public functions in ``jaxtyping.jaxtyped(typechecker=beartype.beartype)``. Because the
modules use ``from __future__ import annotations``, the names in an annotation must be importable at
run time from the module that uses them (hence the plain imports of this module, not
``TYPE_CHECKING`` ones).

Fields typed ``float | Scalar`` (``ScalarLike``) take a Python number or a 0-d floating tensor; a
tensor with ``requires_grad=True`` there carries gradients through the renderer (e.g.
``forward.lights.Medium.g``).
"""

from __future__ import annotations

from jaxtyping import Bool, Float, Int
from torch import Tensor

#: a 0-d floating tensor (a scalar that may require grad)
Scalar = Float[Tensor, ""]
#: a Python number or a 0-d tensor: the scalar parameters that accept a tensor for gradients
ScalarLike = float | Scalar
#: one point (km) or direction in world space, (3,)
Vector3 = Float[Tensor, "3"]
#: one linear RGB triple (irradiance, radiance), (3,)
RGB = Float[Tensor, "3"]
#: points or directions with any leading dimensions, (..., 3)
Points = Float[Tensor, "*batch 3"]
#: a batch of rays' origins or directions, (R, 3)
Rays = Float[Tensor, "R 3"]
#: one value per ray, (R,)
PerRay = Float[Tensor, " R"]
#: an RGB image, (H, W, 3)
Image = Float[Tensor, "H W 3"]
#: a one-channel image (transmittance, depth), (H, W)
ImageMap = Float[Tensor, "H W"]
#: a voxel grid of values (density, extinction, optical depth), (nx, ny, nz)
Volume = Float[Tensor, "nx ny nz"]
#: a floating tensor of any shape (elementwise functions)
AnyFloat = Float[Tensor, "..."]

__all__ = [
    "Bool", "Float", "Int", "Tensor",
    "Scalar", "ScalarLike", "Vector3", "RGB", "Points", "Rays", "PerRay", "Image", "ImageMap", "Volume", "AnyFloat",
]
