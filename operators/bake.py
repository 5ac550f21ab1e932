"""Bake Vertex Radiosity and Bake Lightmaps."""
from __future__ import annotations

import bpy
from bpy.props import BoolProperty

from . import pipeline
from .base import RadiosityJobOperator


class RADIOSITY_OT_bake_vertex(RadiosityJobOperator, bpy.types.Operator):
    """Compute the light at every vertex corner of the meshes with the local pass and store it
    as the colour attribute 'Radiosity' (linear radiance, corner domain so that hard edges and
    material borders stay sharp). Meshes whose modifiers change the topology are skipped"""
    bl_idname = "radiosity.bake_vertex"
    bl_label = "Bake Vertex Radiosity"
    bl_options = {'REGISTER', 'UNDO'}
    operation = "bake_vertex"

    selected_only: BoolProperty(
        name="Selected Only", default=False,
        description="Bake only the selected mesh objects (otherwise every mesh visible to the "
                    "render)")

    def objects(self, context):
        if self.selected_only:
            return [ob.name for ob in context.selected_objects if ob.type == 'MESH']
        return None


def objects_missing_uv(context) -> list:
    """Lightmap objects without their UV map, among those the bake will take (an object the
    render does not see, or a linked one, is skipped by the bake: it gets no UV map either)."""
    return [ob for ob in pipeline.lightmap_objects_to_bake(context, context.scene)
            if pipeline.lightmap_uv_name(ob) is None]


#: Blender keeps at most this many UV maps per mesh.
MAX_UV_MAPS = 8


def create_lightmap_uv(context, ob, name: str = pipeline.LIGHTMAP_UV_DEFAULT) -> str:
    """Add a new UV map ``name`` (Blender makes the name unique: an existing map of that name is
    never reused or repacked) to ``ob`` and fill it with Lightmap Pack; the other maps are
    untouched and the active one restored. Raises SceneError when the mesh has no free slot."""
    from ..core.scene import SceneError
    me = ob.data
    uvs = me.uv_layers
    if len(uvs) >= MAX_UV_MAPS:
        raise SceneError(f"{ob.name} already has {len(uvs)} UV maps, Blender's maximum: remove "
                         f"one, or set Object Properties > Radiosity Lightmap > UV Map to one of "
                         f"them")
    old_active = uvs.active_index if len(uvs) else -1
    layer = uvs.new(name=name, do_init=False)
    if layer is None:
        raise SceneError(f"{ob.name}: Blender refused a new UV map")
    made = layer.name
    uvs.active = layer
    try:
        with context.temp_override(selected_objects=[ob], selected_editable_objects=[ob],
                                   active_object=ob, object=ob):
            bpy.ops.uv.lightmap_pack(PREF_CONTEXT='ALL_FACES', PREF_PACK_IN_ONE=False,
                                     PREF_NEW_UVLAYER=False)
    except Exception:
        uvs.remove(uvs[made])
        if old_active >= 0:
            uvs.active_index = old_active
        raise
    if old_active >= 0:
        uvs.active_index = old_active
    ob.radiosity_lightmap.uv_map = made
    return made


def remove_created_uv_maps(created) -> list:
    """Undo :func:`create_lightmap_uv` for ``created`` ((object name, UV map, the object's
    previous lightmap UV setting), ...): a cancelled or failed bake leaves the meshes as they
    were. Returns the (object name, UV map) pairs removed."""
    removed = []
    for name, uv, old_setting in created:
        ob = bpy.data.objects.get(name)
        if ob is not None and ob.data.uv_layers.get(uv) is not None:
            ob.data.uv_layers.remove(ob.data.uv_layers[uv])
            ob.radiosity_lightmap.uv_map = old_setting
            removed.append((name, uv))
    return removed


class RADIOSITY_OT_bake_lightmaps(RadiosityJobOperator, bpy.types.Operator):
    """Bake a lightmap for every object with 'Bake Lightmap' enabled: the local pass at the
    texel centres of its UV map, dilated into the gutters, saved as EXR and loaded as an image"""
    bl_idname = "radiosity.bake_lightmaps"
    bl_label = "Bake Lightmaps"
    bl_options = {'REGISTER', 'UNDO'}
    operation = "bake_lightmaps"

    # SKIP_SAVE: Blender would otherwise remember a confirmed True for the next click, and
    # new objects would get UV maps without being asked.
    create_missing_uv: BoolProperty(
        name="Create Missing UV Maps", default=False, options={'SKIP_SAVE'},
        description="Objects without a lightmap UV map get a new UV map 'Lightmap' made by "
                    "Lightmap Pack (their other UV maps are left alone)")

    def invoke(self, context, event):
        missing = objects_missing_uv(context)
        if missing and not self.create_missing_uv:
            self.create_missing_uv = True
            names = ", ".join(ob.name for ob in missing[:5]) + (" ..." if len(missing) > 5
                                                               else "")
            return context.window_manager.invoke_confirm(
                self, event, title="Create Lightmap UV Maps?",
                message=f"{names} {'has' if len(missing) == 1 else 'have'} no lightmap UV "
                        f"map. Create '{pipeline.LIGHTMAP_UV_DEFAULT}' with Lightmap Pack?",
                confirm_text="Create and Bake")
        return self.execute(context)

    def before(self, context) -> bool:
        from ..core.scene import SceneError
        self._created = []
        if self.create_missing_uv:
            for ob in objects_missing_uv(context):
                if not ob.data.is_editable:
                    self.report({'ERROR'}, f"{ob.name}: its mesh is linked and cannot get a UV "
                                           f"map")
                    self.revert(context)
                    return False
                old_setting = ob.radiosity_lightmap.uv_map
                try:
                    made = create_lightmap_uv(context, ob)
                except Exception as e:
                    self.revert(context)
                    if isinstance(e, SceneError):
                        msg = str(e)
                    else:
                        msg = f"{ob.name}: Lightmap Pack failed: {type(e).__name__}: {e}"
                        print(msg)
                    self.report({'ERROR'}, msg)
                    return False
                self._created.append((ob.name, made, old_setting))
        return True

    def revert(self, context) -> None:
        remove_created_uv_maps(getattr(self, "_created", []))
        self._created = []


classes = (RADIOSITY_OT_bake_vertex, RADIOSITY_OT_bake_lightmaps)
