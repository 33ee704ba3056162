"""Warp kernels of repose-warp, one module per pipeline stage.

Installed as ``repose_warp.kernels`` (a setuptools package-dir mapping of this top-level folder).
The kernels know nothing of torch: they read and write ``wp.array`` buffers laid out as

* a batch of ``B`` objects, each rendered into its own ``H x W`` image;
* flat pixel index ``i = b * H * W + y * W + x`` (row-major, pixel centres at integer ``(x, y)``);
* all meshes of a batch concatenated: ``faces`` hold global vertex indices and ``face_object`` /
  ``vertex_object`` give the object each face / vertex belongs to.

Modules, in pipeline order: :mod:`.project`, :mod:`.rasterize`, :mod:`.interpolate`, :mod:`.gradient`,
:mod:`.normal_eqs`, :mod:`.solve`.
"""
