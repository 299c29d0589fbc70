r"""The shaded transfer function (paper Eq. 8): Blinn–Phong reflection with the data gradient
as the surface normal.

Pure functions on Dr.Jit values (any variant, scalar included); their float64 numpy twins are
in :mod:`mi_opacorr.twin.shading`; :mod:`mi_opacorr.classification` applies them per sample and
:mod:`mi_opacorr.grid` computes the gradients. Conventions:

- The normal is ``n = -grad D / |grad D|``: it points from dense to less dense material, out
  of a surface. Where the gradient vanishes (flat regions) it has no direction: the normal is
  the zero vector there, so such samples get the ambient term only (never a NaN).
- Sample colour, for lights ``l`` with direction ``w_l`` (towards the light) and irradiance
  ``E_l``, and the view direction ``v`` (towards the camera), ``h_l = (w_l + v) / |w_l + v|``::

      C = base * (k_a + k_d sum_l E_l f(n . w_l)) + k_s sum_l E_l f(n . h_l)^shininess

  with ``f(x) = |x|`` for two-sided lighting (the default: a gradient's sign depends on which
  side of a feature the sample lies) or ``f(x) = max(x, 0)`` (and the specular term only where
  ``n . w_l > 0``) for one-sided lighting.
"""

from __future__ import annotations

import drjit as dr

GRADIENT_SCHEMES = ("grid", "sample")

#: Default gradient scheme: central differences at the 8 cell corners, trilinearly
#: interpolated (the paper's scheme 1; precomputed once, the cheaper one).
DEFAULT_GRADIENT = "grid"

#: Default step of the sample scheme's central differences, in voxels.
DEFAULT_GRADIENT_STEP = 1.0

#: Default Blinn–Phong coefficients (ambient + diffuse + specular = 1 keeps C <= 1 for one
#: light of unit irradiance) and exponent.
DEFAULT_AMBIENT = 0.1
DEFAULT_DIFFUSE = 0.7
DEFAULT_SPECULAR = 0.2
DEFAULT_SHININESS = 20.0

#: A gradient whose normalized data (D / M) changes by less than this over one unit step has
#: no direction: its normal is zero (ambient only). Relative, so it does not depend on the
#: data range or the voxel size.
ZERO_GRADIENT = 1e-6


def outward_normal(gradient, min_length_sq: float):
    """``-gradient / |gradient|``, or the zero vector where ``|gradient|^2 <= min_length_sq``."""
    length_sq = dr.squared_norm(gradient)
    has_direction = length_sq > min_length_sq
    scale = dr.select(has_direction, -dr.rsqrt(dr.select(has_direction, length_sq, 1.0)), 0.0)
    return gradient * scale


def half_vector(direction, view):
    """Blinn's half vector ``(w + v) / |w + v|``."""
    return dr.normalize(direction + view)


def blinn_phong(normal, view, lights, base_color, ambient: float, diffuse: float,
                specular: float, shininess: float, two_sided: bool):
    """Sample colour of the shaded transfer function (see the module docstring).

    ``lights`` is a list of ``(direction towards the light, irradiance)`` pairs (unit vectors
    and colours) or ``(direction, irradiance, half vector)`` triples where the half vector is
    known (directional lights: once per ray); ``view`` is the unit vector towards the camera.
    Returns a colour of the same type as ``base_color`` times the irradiances.
    """
    # An integral exponent is traced as a chain of multiplications, not exp(s log x).
    exponent = int(shininess) if float(shininess).is_integer() else shininess
    diffuse_sum = 0.0
    specular_sum = 0.0
    for direction, irradiance, *known_half in lights:
        half = known_half[0] if known_half else half_vector(direction, view)
        n_dot_l = dr.dot(normal, direction)
        n_dot_h = dr.dot(normal, half)
        if two_sided:
            lit_l, lit_h = dr.abs(n_dot_l), dr.abs(n_dot_h)
        else:
            lit_l = dr.maximum(n_dot_l, 0.0)
            lit_h = dr.select(n_dot_l > 0.0, dr.maximum(n_dot_h, 0.0), 0.0)
        diffuse_sum += irradiance * lit_l
        specular_sum += irradiance * dr.power(lit_h, exponent)
    return base_color * (ambient + diffuse * diffuse_sum) + specular * specular_sum
