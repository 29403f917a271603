"""Musculoskeletal models carried with the registration: muscles, wrapping and inertia.

* :mod:`.data` -- plain data of what is attached to the bones (mm, world frame);
* :mod:`.carry` -- local affine fits that carry points, frames, radii and mass properties;
* :mod:`.params` -- optimal fibre and tendon slack lengths (Modenese et al. 2016);
* :mod:`.mjcf_model` -- MuJoCo models: read, patch, refit muscles, check;
* :mod:`.personalise` -- the one call: template + subject bones -> subject model.
"""
