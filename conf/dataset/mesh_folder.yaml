# Any folder of meshes: every mesh file (obj/glb/gltf/ply/stl/off) directly in it is an object named
# after its stem, and every sub-folder holding one mesh file is an object named after the sub-folder
# (any name, spaces and non-ASCII letters included).
_target_: stages.datasets.loaders.MeshFolder
name: mesh_folder
root: ???             # required: dataset.root=/path/to/folder
num_objects: null     # all objects
base_seed: 0
mesh_resolution: 0
extent: 0.9
objects: null
up: auto              # up axis of the files, turned to the canonical +z: auto (+y for .glb/.gltf,
                      # whose specification is y up; +z for obj/ply/stl/off) or +x -x +y -y +z -z
