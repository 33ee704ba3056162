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
