"""fireflakes for Blender: generate fire flakes (embers) from an OpenVDB fire sequence.

File > Import > "Fire flakes from VDB sequence" (operator `fireflakes.generate`): pick any one .vdb
of a sequence; the add-on finds the frame pattern and range from the files beside it, runs the
`fireflakes` tool (path in the add-on preferences; default `fireflakes` on PATH) and imports its
animated USD stage as a point cloud (velocity, temperature, age, life, radius per point) ready for a
Geometry Nodes instancer.

Scripts and render farms (`blender -b`, or the `bpy` module) get the same operator, run
synchronously:

    bpy.ops.fireflakes.generate(filepath="/cache/fire_0001.vdb", output_dir="/tmp/flakes",
                                amount=0.5, seed=3, method="neural")
"""

bl_info = {
    "name": "fireflakes",
    "author": "fireflakes authors",
    "version": (0, 1, 0),
    "blender": (4, 2, 0),
    "location": "File > Import > Fire flakes from VDB sequence",
    "description": "Generate fire flakes (embers) from an OpenVDB fire sequence with the fireflakes tool",
    "category": "Import-Export",
}


def register():
    from . import addon

    addon.register()


def unregister():
    from . import addon

    addon.unregister()
