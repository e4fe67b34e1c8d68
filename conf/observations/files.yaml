# Guidance rays come from the user's own files, one per object, in the canonical frame:
#   <root>/<object_id>.npz  with points (N, 3) and origins (N, 3) or origin (3,), or
#   <root>/<object_id>.json listing depth views {"depth": "<file.npy>", "K": 3x3, "cam_to_world": 4x4}
#   (or "depth": a 16-bit "<file.png>" with "depth_scale": depth = value x depth_scale, 0.001 for millimetres).
#   A view's optional "mask" (an image, non-zero on the object) drops every other reading (the table, other objects).
# Non-finite points are dropped and counted; a file with no point inside the cube is refused.
# They replace the rays of `ours`, `ours_mv` and `spacecontrol`; the conditioning image and the
# pointmap of `matching_cond` still come from the render stage. The cache key holds the files'
# content hash (observations.content_sha256 is filled in before any work; do not set it).
# frame: canonical (the files are in the canonical frame) or mesh (in the object's mesh file's own
# frame and units, as a scan registered to its mesh is: each file is moved by the similarity that
# puts its mesh into the cube; mesh_folder and gso30 only). to_canonical holds those similarities,
# filled in before any work (do not set it).
source: files
root: ???
frame: canonical
content_sha256: null
to_canonical: null
