"""Blender add-on (placeholder)."""
def register():
    pass
def unregister():
    pass
