"""Tissue Cartography for Blender: the add-on of the tissuecarto extension.

Operators under ``bpy.ops.tissuecarto.*`` with buttons in the "Tissue Cartography" tab of the
3D view's sidebar; each calls the library. Build the installable extension with
``tissuecarto blender-extension --out DIR`` (:mod:`.extension`). The modules :mod:`.convert`,
:mod:`.runs`, :mod:`.movie_job` and :mod:`.extension` import without bpy; the others need it.
"""

__all__ = ["register", "unregister"]


def _classes():
    from . import operators, panel, settings, timeline

    return [settings.TissuecartoSettings, *operators.CLASSES, *timeline.CLASSES, *panel.CLASSES]


def register() -> None:
    """Register the add-on's classes, the scene settings and the frame-change handler."""
    import bpy

    from .timeline import on_frame_change

    for cls in _classes():
        bpy.utils.register_class(cls)
    from .settings import TissuecartoSettings

    bpy.types.Scene.tissuecarto = bpy.props.PointerProperty(type=TissuecartoSettings)
    if on_frame_change not in bpy.app.handlers.frame_change_post:
        bpy.app.handlers.frame_change_post.append(on_frame_change)


def unregister() -> None:
    import bpy

    from .timeline import on_frame_change

    if on_frame_change in bpy.app.handlers.frame_change_post:
        bpy.app.handlers.frame_change_post.remove(on_frame_change)
    del bpy.types.Scene.tissuecarto
    for cls in reversed(_classes()):
        bpy.utils.unregister_class(cls)
