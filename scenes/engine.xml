<!-- engine: volvis engine; column x = 255 approximate, the rest exact; dims 256x256x128, spacing
     1:1:1, scaled so the largest side spans [-1, 1]. Gray transfer
     function, max_value 255. Camera: oblique view from the front-right-top, z up.
     Generate the volume first: python scripts/make_volumes.py engine -->
<scene version="3.0.0">
    <default name="correction" value="newman"/>
    <default name="oversampling" value="5"/>
    <default name="resolution" value="512"/>
    <default name="termination_threshold" value="0.99"/>
    <default name="sample_offset" value="0.5"/>
    <default name="max_value" value="255"/>
    <default name="transfer" value="gray"/>
    <default name="gradient" value="grid"/>
    <default name="jitter" value="false"/>
    <default name="preintegration_resolution" value="256"/>
    <!-- transfer function: empty = Eq 7; "v0 a0 v1 a1 ..." / "v0 r0 g0 b0 ..." or a preset -->
    <default name="opacity_points" value=""/>
    <default name="color_points" value=""/>
    <default name="transfer_function" value=""/>
    <default name="volume" value="generated/engine.vol"/>

    <integrator type="opacorr" id="integrator">
        <string name="correction" value="$correction"/>
        <integer name="oversampling" value="$oversampling"/>
        <float name="max_value" value="$max_value"/>
        <float name="termination_threshold" value="$termination_threshold"/>
        <float name="sample_offset" value="$sample_offset"/>
        <string name="transfer" value="$transfer"/>
        <string name="gradient" value="$gradient"/>
        <boolean name="jitter" value="$jitter"/>
        <integer name="preintegration_resolution" value="$preintegration_resolution"/>
        <string name="opacity_points" value="$opacity_points"/>
        <string name="color_points" value="$color_points"/>
        <string name="transfer_function" value="$transfer_function"/>
        <volume type="gridvolume" name="volume">
            <string name="filename" value="$volume"/>
            <transform name="to_world">
                <translate value="-0.5 -0.5 -0.5"/>
                <scale value="2 2 1"/>
            </transform>
        </volume>
    </integrator>

    <!-- Key light of the shaded transfer function (gray ignores it): light travelling
         along this direction, from above the camera. -->
    <emitter type="directional">
        <vector name="direction" value="-1.5, 2.0, -3.0"/>
        <rgb name="irradiance" value="1, 1, 1"/>
    </emitter>

    <sensor type="orthographic">
        <transform name="to_world">
            <scale value="1.1 1.1 1"/>
            <lookat origin="2.0, -1.6, 1.8" target="0, 0, 0" up="0, 0, 1"/>
        </transform>
        <sampler type="stratified">
            <integer name="sample_count" value="1"/>
            <boolean name="jitter" value="false"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$resolution"/>
            <integer name="height" value="$resolution"/>
            <string name="pixel_format" value="rgb"/>
            <rfilter type="box"/>
        </film>
    </sensor>
</scene>
