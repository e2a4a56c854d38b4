"""fem_jax: differentiable quasi-static FEM for soft robots with embedded flex sensors."""
from .element import ELEMENTS, TET4, TET10
from .materials import MATERIALS, cauchy_stress, energy_density, lame
from .mesh import Mesh, MeshError, box_mesh, boundary_faces, check_mesh, embed_points, mesh_from_stl, with_sets
from .model import (FaceLoad, Model, Pad, Params, build_model, chamber_volume, constraint_length_error, effector_angles,
                    effector_positions, energy, external_forces, full_displacement, internal_forces, make_params, residual,
                    strain_energy, tangent_values, total_length_error)
from . import batch, estimator, files, inverse, reduced, solver
from .batch import differentiable_estimate_batch, estimate_batch, implicit_batch
from .files import atomic_write, write_json
from .inverse import EstimateResult, InverseSpec, Status, estimate, residual_noise
from .solver import EquilibriumResult, NewtonOptions, equilibrium, scale_loads, solve_full, validate_params
from .vtu import element_stress, von_mises, write_vtu
