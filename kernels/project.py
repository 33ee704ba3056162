"""Vertex transform and pinhole projection, batched over objects (the camera model is :mod:`.camera`)."""

import warp as wp

from .camera import object_to_camera, project


@wp.kernel
def transform_and_project(
    vertices_obj: wp.array(dtype=wp.vec3),
    vertex_object: wp.array(dtype=wp.int32),
    poses: wp.array(dtype=wp.mat44),
    intrinsics: wp.array(dtype=wp.mat33),
    vertices_cam: wp.array(dtype=wp.vec3),
    vertices_px: wp.array(dtype=wp.vec3),
):
    """Object frame -> camera frame -> pixels; launch dim = total vertices of the batch.

    ``vertices_px[i] = (u, v, z)`` (see :func:`.camera.project`). For ``z <= 0`` the pixel coordinates are
    meaningless; the rasteriser discards such triangles through its near plane.
    """
    i = wp.tid()
    b = vertex_object[i]
    xc = object_to_camera(poses[b], vertices_obj[i])
    vertices_cam[i] = xc
    vertices_px[i] = project(intrinsics[b], xc)


@wp.func
def project_adjoint(K: wp.mat33, xc: wp.vec3, adj_px: wp.vec3):
    """``d(adj_px . project(K, xc)) / d xc``: the vector-Jacobian product of :func:`.camera.project`.

    For ``z > 0``, ``du/dX_c = K[0, :] / z - e_z u / z`` and ``dv/dX_c = K[1, :] / z - e_z v / z``; the depth
    output passes its adjoint to ``z`` unchanged. For ``z <= 0`` the pixel coordinates are the constant 0 (no
    gradient), as in ``project``.
    """
    g = wp.vec3(0.0, 0.0, adj_px[2])
    z = xc[2]
    if z > 0.0:
        inv_z = 1.0 / z
        p = K * xc
        au = adj_px[0] * inv_z
        av = adj_px[1] * inv_z
        g += wp.vec3(au * K[0, 0] + av * K[1, 0], au * K[0, 1] + av * K[1, 1],
                     au * K[0, 2] + av * K[1, 2] - (au * p[0] + av * p[1]) * inv_z)
    return g


ADJOINT_BLOCK = 256  # threads per object of transform_and_project_adjoint


@wp.kernel
def transform_and_project_adjoint(
    vertices_obj: wp.array(dtype=wp.vec3),
    vertex_offsets: wp.array(dtype=wp.int32),
    poses: wp.array(dtype=wp.mat44),
    intrinsics: wp.array(dtype=wp.mat33),
    adj_vertices_cam: wp.array(dtype=wp.vec3),
    adj_vertices_px: wp.array(dtype=wp.vec3),
    adj_poses: wp.array(dtype=wp.mat44),
):
    """The pose adjoint of :func:`transform_and_project`: ``adj_poses[b] += sum_i dL/dT_b`` over object ``b``'s
    vertices ``vertex_offsets[b] .. vertex_offsets[b + 1]``, one block per object
    (``wp.launch_tiled(dim=[B], block_dim=ADJOINT_BLOCK)``).

    Warp's generated adjoint adds every vertex's 16 pose entries to ``adj_poses[b]`` with atomics from every
    thread, all on the same 16 addresses, which serialises them (0.8 ms a call for 16 objects on an H100). Here
    each thread sums its vertices' outer products ``g (x, 1)^T`` in registers (``g`` the camera-frame adjoint of
    the vertex, ``x`` its object-frame position), the block sums them in shared memory, and one tile atomic adds
    the result. The bottom row of ``adj_poses`` gets nothing (it is not read). No gradient goes to the vertices
    or the intrinsics. Not taped: it runs inside the tape's backward (:meth:`repose_warp.render.RenderBuffers.launch`).
    """
    b, lane = wp.tid()
    T = poses[b]
    K = intrinsics[b]
    acc = wp.mat44()
    for i in range(vertex_offsets[b] + lane, vertex_offsets[b + 1], wp.block_dim()):
        x = vertices_obj[i]
        g = adj_vertices_cam[i] + project_adjoint(K, object_to_camera(T, x), adj_vertices_px[i])
        acc += wp.mat44(g[0] * x[0], g[0] * x[1], g[0] * x[2], g[0],
                        g[1] * x[0], g[1] * x[1], g[1] * x[2], g[1],
                        g[2] * x[0], g[2] * x[1], g[2] * x[2], g[2],
                        0.0, 0.0, 0.0, 0.0)
    total = wp.tile_sum(wp.tile(acc, preserve_type=True))
    wp.tile_atomic_add(adj_poses, total, offset=b)
