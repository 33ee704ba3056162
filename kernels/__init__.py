"""Warp kernels of repose-warp, one module per pipeline stage.

Imported as ``repose_warp.kernels`` (``repose_warp/kernels`` links to this top-level folder; wheels hold a copy).
The kernels know nothing of torch: they read and write ``wp.array`` buffers laid out as

* a batch of ``B`` objects, each rendered into its own ``H x W`` image;
* flat pixel index ``i = b * H * W + y * W + x`` (row-major, pixel centres at integer ``(x, y)``);
* all meshes of a batch concatenated: ``faces`` hold global vertex indices and ``face_object`` /
  ``vertex_object`` give the object each face / vertex belongs to.

Modules, in pipeline order: :mod:`.camera` (pose, projection and its Jacobian: the camera model, once),
:mod:`.pyramid` (coarse-to-fine levels), :mod:`.project`, :mod:`.bounds` (per-object pixel rectangles),
:mod:`.rasterize`, :mod:`.interpolate`,
:mod:`.gradient`, :mod:`.robust` (M-estimator weights), :mod:`.normal_eqs` (region rules, residual and Jacobian,
reduction), :mod:`.solve` (damped solve, trust region, step acceptance, convergence flags), :mod:`.reduce_step` (the
reduction with the step after it, in one launch), :mod:`.records`
(the result's records, gathered in one launch), :mod:`.validate` (the inputs' value checks on the device, per object).
"""
