# GSO-30 in its on-disk format: <root>/<name>/meshes/model.obj (+ texture), z up, metres.
_target_: stages.datasets.loaders.GSO30
name: gso30
root: ???             # required: dataset.root=/path/to/gso
num_objects: null     # all 30
base_seed: 0
mesh_resolution: 0    # unused (real meshes)
extent: 0.9
objects: null
up: auto              # up axis of the files (auto: +y for glTF, +z otherwise; or +x -x +y -y +z -z)
