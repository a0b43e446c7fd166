"""magheading — magnetic heading with in-flight identification of the carrier's own field.

Conventions (fixed here once; every module follows them and ``tests/test_frames.py`` checks them)
================================================================================================

Frames
------
``n``  navigation frame, NED: x north (geographic), y east, z down.
``m``  magnetic frame: NED rotated about its z axis by the declination ``D`` so that x points
       to magnetic north.  A geographic azimuth ``ψ`` and a magnetic one ``ψ_m`` obey
       ``ψ = ψ_m + D``.
``b``  body frame, FRD: x forward, y right wing, z down.
``s``  sensor frame of the magnetometer; ``r_b = M_bs @ r_s`` with a fixed, user-given axis map
       ``M_bs`` (orthonormal, often a signed permutation).

Attitude
--------
Euler angles in the ZYX (yaw–pitch–roll) order: yaw/heading ``ψ``, pitch ``ϑ``, roll ``γ``.
``C_bn = R_x(γ) R_y(ϑ) R_z(ψ)`` maps a vector's NED components into body components, with the
passive elementary rotations ``R_z(ψ) = [[cψ, sψ, 0], [-sψ, cψ, 0], [0, 0, 1]]`` etc.  In
:mod:`scipy.spatial.transform` terms ``Rotation.from_euler("ZYX", [ψ, ϑ, γ]).as_matrix()`` is
``C_nb = C_bn.T`` (intrinsic, upper case).  Positive pitch is nose up, positive roll is right
wing down, heading increases clockwise seen from above (north → east).

The Earth field
---------------
In the magnetic frame ``T_m = T · [cos I, 0, sin I]`` with total intensity ``T`` (nT) and
inclination ``I`` (rad, positive when the field points down).  Declination ``D`` is positive east.
In body axes ``H = C_bn(ψ_m, ϑ, γ) · T_m`` = ``[X, Y, Z]``.

The carrier field (Poisson)
---------------------------
``r = (I₃ + A) · H + p + v`` with the induced (soft-iron) matrix
``A = [[a, b, c], [d, e, f], [g, h, k]]`` (dimensionless) and the permanent (hard-iron) field
``p = [P, Q, R]`` (nT).  The nine induced coefficients are always listed in the order
``a b c d e f g h k``.

Units
-----
Inside the package: nT, rad, s, m.  Degrees appear only at the input/output boundary and every
column or argument in degrees says so in its name (``pitch_deg``, ``heading_mag_sigma_deg``).
Angles are wrapped to ``(-π, π]`` (:func:`magheading.frames.wrap_angle`); headings reported in
degrees are in ``[0, 360)``.

Time
----
``time_s`` is seconds from the start of a record, strictly increasing.  ``yaw_rate_dps`` on row
``k`` is the mean rate of the Euler heading over ``(t_{k-1}, t_k]``, so
``ψ(t_k) = ψ(t_{k-1}) + yaw_rate_dps[k] · (t_k − t_{k−1})`` (row 0's value is unused).
"""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["__version__"]
