"""Render docs/blender.png headless: a projected texture on a mesh, through the add-on.

    BLENDER_USER_RESOURCES=DIR python-with-bpy scripts/blender_screenshot.py EXTENSION.zip \
        MESH.obj VOLUME.tif OUT.png [ENGINE]

Installs the extension zip, loads the mesh and the volume with the add-on's operators,
projects (grid 512, layer at offset 0) and renders with ENGINE (default BLENDER_EEVEE_NEXT;
BLENDER_WORKBENCH and CYCLES work too).
"""

import sys

import bpy
from mathutils import Vector

zip_path, mesh_path, volume_path, out = sys.argv[1:5]
engine = sys.argv[5] if len(sys.argv) > 5 else "BLENDER_EEVEE_NEXT"
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default",
                                         enable_on_install=True)
for obj in list(bpy.data.objects):
    bpy.data.objects.remove(obj)
assert bpy.ops.tissuecarto.load_volume(filepath=volume_path) == {"FINISHED"}
assert bpy.ops.tissuecarto.load_mesh(filepath=mesh_path) == {"FINISHED"}
obj = bpy.context.active_object
assert bpy.ops.tissuecarto.project(offsets="0", grid=512, margin=0.005) == {"FINISHED"}
bpy.ops.object.shade_smooth()

corners = [Vector(c) for c in obj.bound_box]
centre = sum(corners, Vector()) / 8
size = max((c - centre).length for c in corners)
scene = bpy.context.scene
cam_data = bpy.data.cameras.new("camera")
cam_data.lens = 60
cam = bpy.data.objects.new("camera", cam_data)
scene.collection.objects.link(cam)
cam.location = centre + Vector((0.55, -1.0, 0.65)).normalized() * size * 3.3
cam.rotation_euler = (centre - cam.location).to_track_quat("-Z", "Y").to_euler()
scene.camera = cam
sun = bpy.data.objects.new("sun", bpy.data.lights.new("sun", "SUN"))
sun.data.energy = 2.5
sun.rotation_euler = (0.6, 0.2, 0.8)
scene.collection.objects.link(sun)
world = scene.world or bpy.data.worlds.new("world")
scene.world = world
world.use_nodes = True
world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.05, 0.05, 0.06, 1)
world.node_tree.nodes["Background"].inputs["Strength"].default_value = 1.0
scene.render.engine = engine
if engine == "BLENDER_WORKBENCH":
    scene.display.shading.light = "STUDIO"
    scene.display.shading.color_type = "TEXTURE"
if engine == "BLENDER_EEVEE_NEXT":
    scene.eevee.taa_render_samples = 8  # software OpenGL here: 64 samples take 9 minutes
if engine == "CYCLES":
    scene.cycles.samples = 32
    scene.cycles.device = "CPU"
scene.view_settings.view_transform = "Standard"
scene.render.resolution_x, scene.render.resolution_y = 960, 600
scene.render.film_transparent = False
scene.render.image_settings.file_format = "PNG"
scene.render.filepath = out
bpy.ops.render.render(write_still=True)
print("rendered", out, "with", engine)
