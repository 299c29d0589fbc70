<!-- lobster_small: KVS's downsampled volvis lobster (exact uint8), dims 120x120x34 (the paper's Sec. 4.4 data), no spacing given: placed in the full lobster's box (301x324x56 at
     1:1:1.4), the largest side spanning [-1, 1]. Gray transfer
     function, max_value 255. Camera: top view along -z (the lobster lies in the x-y plane), image rows follow the slices' rows.
     Generate the volume first: python scripts/make_volumes.py lobster_small -->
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
    <default name="volume" value="generated/lobster_small.vol"/>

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
                <scale value="1.85802 2 0.483951"/>
            </transform>
        </volume>
    </integrator>

    <!-- Key light of the shaded transfer function (gray ignores it): light travelling
         along this direction, from above the camera. -->
    <emitter type="directional">
        <vector name="direction" value="0.6, -0.8, -2.0"/>
        <rgb name="irradiance" value="1, 1, 1"/>
    </emitter>

    <sensor type="orthographic">
        <transform name="to_world">
            <scale value="1.1 1.1 1"/>
            <lookat origin="0, 0, 3" target="0, 0, 0" up="0, -1, 0"/>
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
