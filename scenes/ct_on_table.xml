<!-- ct_on_table: the volvis engine CT (256x256x128 8-bit, exact but one column) standing on a
     diffuse table before a mirror, under an area light, in a constant sky. The scene is an
     ordinary Mitsuba scene for 'path' (table, mirror, lights, sky, camera); 'opacorr' is
     wrapped around its integrator and traces its light paths itself (scene_light = paths,
     mi_opacorr.light_paths): every path segment is marched through the volume up to its
     surface and every shadow ray through the volume's transmittance, so the engine shadows
     the table from the sun and the area light and stands in the mirror.
     scene_light = composite renders the old way: the nested 'path' alone behind the volume,
     L = L_volume + T L_path (no shadow, an empty mirror). The sun (a directional emitter)
     also lights the volume's Blinn-Phong shading.
     The volume is read from the data folder in place (opacorr_grid; no copy):
     python -m mi_opacorr render scenes/ct_on_table.xml -D volume=$MI_OPACORR_DATA/engine/...raw
     or python scripts/ct_on_table.py (which finds the data folder itself). -->
<scene version="3.0.0">
    <default name="correction" value="newman"/>
    <default name="oversampling" value="2"/>
    <default name="resolution" value="480"/>  <!-- the image's width -->
    <default name="height" value="360"/>
    <default name="spp" value="32"/>
    <default name="max_depth" value="6"/>
    <default name="termination_threshold" value="0.99"/>
    <default name="sample_offset" value="0.5"/>
    <default name="scene_light" value="paths"/>
    <default name="transfer" value="shaded"/>
    <default name="opacity_points" value="0 0 70 0 110 0.06 180 0.5 255 0.9"/>
    <default name="color_points" value="70 0.75 0.4 0.2 140 0.85 0.65 0.45 255 0.95 0.95 0.95"/>
    <default name="volume" value="../../shared/data/engine/engine_256x256x128_uint8_aligned.raw"/>

    <integrator type="opacorr" id="integrator">
        <string name="correction" value="$correction"/>
        <integer name="oversampling" value="$oversampling"/>
        <float name="termination_threshold" value="$termination_threshold"/>
        <float name="sample_offset" value="$sample_offset"/>
        <string name="scene_light" value="$scene_light"/>
        <string name="transfer" value="$transfer"/>
        <string name="opacity_points" value="$opacity_points"/>
        <string name="color_points" value="$color_points"/>
        <float name="ambient" value="0.25"/>
        <float name="diffuse" value="0.7"/>
        <float name="specular" value="0.25"/>
        <texture type="opacorr_grid" name="volume">
            <string name="filename" value="$volume"/>
            <string name="format" value="raw"/>
            <string name="dims" value="256 256 128"/>
            <string name="dtype" value="uint8"/>
            <transform name="to_world">
                <translate value="-0.5 -0.5 -0.5"/>
                <scale value="2 2 1"/>
            </transform>
        </texture>
        <!-- the scene's own integrator: everything that is not the volume -->
        <integrator type="path">
            <integer name="max_depth" value="$max_depth"/>
        </integrator>
    </integrator>

    <!-- the table: the engine's box stands on it (z = -0.5) -->
    <shape type="rectangle">
        <transform name="to_world">
            <scale value="3.5 3.5 1"/>
            <translate value="0 0 -0.5"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.45, 0.32, 0.22"/>
        </bsdf>
    </shape>

    <!-- a mirror standing on the table behind the engine, facing the camera's side -->
    <shape type="rectangle">
        <transform name="to_world">
            <scale value="0.9 0.6 1"/>
            <rotate x="1" angle="90"/>
            <rotate z="1" angle="45"/>
            <translate value="-1.4 1.4 0.1"/>
        </transform>
        <bsdf type="conductor">
            <string name="material" value="none"/>
        </bsdf>
    </shape>

    <!-- an area light above and behind the engine, facing down -->
    <shape type="rectangle">
        <transform name="to_world">
            <rotate x="1" angle="180"/>
            <scale value="1.2 1.2 1"/>
            <translate value="-3.0 0.5 4.0"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="6, 6, 5.5"/>
        </emitter>
    </shape>

    <!-- the sun: lights the table and the volume's shading -->
    <emitter type="directional">
        <vector name="direction" value="0.6, 0.75, -0.75"/>
        <rgb name="irradiance" value="1.2, 1.1, 1.0"/>
    </emitter>

    <!-- the sky, seen through the volume and reflected by the table -->
    <emitter type="constant">
        <rgb name="radiance" value="0.25, 0.3, 0.4"/>
    </emitter>

    <sensor type="perspective">
        <float name="fov" value="38"/>
        <transform name="to_world">
            <lookat origin="3.4, -2.8, 2.1" target="0, 0, -0.15" up="0, 0, 1"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$resolution"/>
            <integer name="height" value="$height"/>
            <string name="pixel_format" value="rgb"/>
        </film>
    </sensor>
</scene>
