"""glTF 2.0 / GLB ingest, one module per part of the format:

container   GLB chunks, JSON, URIs (data: and files inside the scene's folder), buffers
checks      JSON type checks (`as_int`, `as_dict`, ...) and section / entry lookup
extensions  supported / ignored / refused extensions, the asset version
accessors   buffer views, strided and sparse accessors -> numpy
materials   materials, textures, images (decoded lazily, sRGB -> linear)
nodes       scene roots, graph checks, instance counting, transforms, the walk, GPU instancing
lights      KHR_lights_punctual lights and perspective cameras
meshes      primitives, morph targets, world-space parts, assembly into a Scene
loader      one load in order

`renderer.scene.load_scene` is the entry point; the service's upload checks use `container`.
"""
