"""Geometry: mesh I/O and cleaning, differential operators, Poisson solves, quality metrics.

Conventions: ``V`` (V, 3) vertices, ``F`` (F, 3) int faces; ``G`` the per-face gradient (3F × V, as ``igl.grad``),
``M`` face areas, ``L = Gᵀ M G`` the positive semi-definite cotangent stiffness matrix.

Public names, grouped:

- Meshes (``_mesh.py``): ``Mesh``, ``MeshSource``, ``MeshError``, ``load_mesh``, ``mesh_from_arrays``, ``save_mesh``.
- Operators (``_operators.py``): ``cotangent_laplacian``, ``cotangent_weights``, ``face_areas``, ``face_normals``,
  ``gradient_operator``.
- Poisson system and solves (``_poisson.py``): ``PoissonSystem``, ``poisson_system`` (optionally with fixed,
  Dirichlet vertices), ``solve_poisson``, ``poisson_change``, ``vertices_from_laplacian``, ``vertices_from_jacobians``, ``laplacian_coordinates``, ``face_jacobians``,
  ``jacobian_rhs``, ``BACKENDS``; the host solver and how it is called (benchmarks and probes time them):
  ``HostCholesky``, ``host_call``, ``host_columns``, ``host_columns_pure_callback``, ``FAST_HOST_CALL``.
- Localized deformation (``_region.py``): ``Region``, ``RegionError``, ``region_mask``, ``region_change``,
  ``load_region``, ``REGION_RINGS``.
- Principal stretches (``_stretch.py``): ``face_stretches``, ``shrink_energy`` (a regulariser against thinning),
  ``anisotropy_energy`` (against needles).
- Contact (``_contact.py``): ``contact_energy`` (a regulariser against parts pressed into each other),
  ``mean_edge_length``.
- Quality metrics (``_quality.py``): ``angle_defect``, ``aspect_ratio``, ``gaussian_curvature_similarity``,
  ``mean_aspect_ratio``, ``self_intersecting_faces``, ``self_intersection_ratio``; the self-intersection test's
  broad and narrow phases ``candidate_pairs``, ``integer_shift``, ``triangles_meet``.
"""

from ._host_call import FAST_HOST_CALL, host_columns, host_columns_pure_callback
from ._mesh import Mesh, MeshError, MeshSource, load_mesh, mesh_from_arrays, save_mesh
from ._operators import cotangent_laplacian, cotangent_weights, face_areas, face_normals, gradient_operator
from ._poisson import (
    BACKENDS,
    PoissonSystem,
    face_jacobians,
    host_call,
    jacobian_rhs,
    laplacian_coordinates,
    poisson_change,
    poisson_system,
    solve_poisson,
    vertices_from_jacobians,
    vertices_from_laplacian,
)
from ._poisson import _HostCholesky as HostCholesky
from ._region import REGION_RINGS, Region, RegionError, load_region, region_change, region_mask
from ._quality import (
    angle_defect,
    aspect_ratio,
    gaussian_curvature_similarity,
    mean_aspect_ratio,
    self_intersecting_faces,
    self_intersection_ratio,
)
from ._stretch import anisotropy_energy, face_stretches, shrink_energy
from ._contact import contact_energy, mean_edge_length
from ._quality import _candidate_pairs as candidate_pairs
from ._quality import _integer_shift as integer_shift
from ._quality import _triangles_meet as triangles_meet

__all__ = [
    # meshes
    "Mesh", "MeshError", "MeshSource", "load_mesh", "mesh_from_arrays", "save_mesh",
    # operators
    "cotangent_laplacian", "cotangent_weights", "face_areas", "face_normals", "gradient_operator",
    # Poisson system and solves
    "BACKENDS", "PoissonSystem", "face_jacobians", "jacobian_rhs", "laplacian_coordinates", "poisson_system",
    "poisson_change", "solve_poisson", "vertices_from_jacobians", "vertices_from_laplacian",
    "FAST_HOST_CALL", "HostCholesky", "host_call", "host_columns", "host_columns_pure_callback",
    # localized deformation
    "REGION_RINGS", "Region", "RegionError", "load_region", "region_change", "region_mask",
    # principal stretches
    "anisotropy_energy", "face_stretches", "shrink_energy",
    # contact
    "contact_energy", "mean_edge_length",
    # quality metrics
    "angle_defect", "aspect_ratio", "gaussian_curvature_similarity", "mean_aspect_ratio", "self_intersecting_faces",
    "self_intersection_ratio", "candidate_pairs", "integer_shift", "triangles_meet",
]
