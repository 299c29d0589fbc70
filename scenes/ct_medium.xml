<!-- ct_medium: the volvis engine CT as a participating medium (opacorr_medium) for Mitsuba's
     volpath: the same grid and transfer function as the opacorr integrator, turned into
     sigma_t = -ln(1 - a) / unit_step (Lacroute's continuous limit) and sigma_s = albedo
     sigma_t, so volpath traces multiple scattering through it. No emission, no per-voxel
     correction, no shading (see mi_opacorr/medium.py). The medium fills a null-BSDF cube
     whose box is the grid's (a cube spans [-1, 1]^3, the grid [0, 1]^3).
     python -m mi_opacorr render scenes/ct_medium.xml -D volume=$MI_OPACORR_DATA/engine/...raw
     or mi.load_file("scenes/ct_medium.xml", volume=...). -->
<scene version="3.0.0">
    <default name="resolution" value="320"/>
    <default name="height" value="240"/>
    <default name="spp" value="64"/>
    <default name="max_depth" value="8"/>
    <default name="albedo" value="0.8"/>
    <default name="opacity_points" value="0 0 70 0 110 0.06 180 0.5 255 0.9"/>
    <default name="volume" value="../../shared/data/engine/engine_256x256x128_uint8_aligned.raw"/>

    <integrator type="volpath">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <shape type="cube">
        <transform name="to_world">
            <scale value="1 1 0.5"/>
        </transform>
        <bsdf type="null"/>
        <medium type="opacorr_medium" name="interior">
            <string name="opacity_points" value="$opacity_points"/>
            <float name="albedo" value="$albedo"/>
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
        </medium>
    </shape>

    <shape type="rectangle">
        <transform name="to_world">
            <scale value="3.5 3.5 1"/>
            <translate value="0 0 -0.5"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.45, 0.32, 0.22"/>
        </bsdf>
    </shape>

    <emitter type="directional">
        <vector name="direction" value="0.6, 0.75, -0.75"/>
        <rgb name="irradiance" value="2.4, 2.2, 2.0"/>
    </emitter>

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
