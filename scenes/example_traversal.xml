<!-- travlab example: the "traversal" integrator on a self-contained scene (no external files).
     Render it with
         travlab render scenes/example_traversal.xml --out ao.exr --png ao.png
     or from Python (after `import travlab`): mi.render(mi.load_file("scenes/example_traversal.xml")).
     Every traversal flag (loop, postpone, int_minmax, triangle_test, ...) may be set here too. -->
<scene version="3.0.0">
    <default name="spp" value="1"/>
    <default name="resx" value="480"/>
    <default name="resy" value="360"/>
    <default name="rays" value="ao"/>

    <integrator type="traversal">
        <string name="rays" value="$rays"/>          <!-- primary | ao | diffuse -->
        <string name="config" value="kepler"/>       <!-- preset; flags below override it -->
        <boolean name="int_minmax" value="true"/>
        <float name="ao_radius" value="1.5"/>
        <integer name="samples" value="32"/>         <!-- AO / diffuse rays per camera sample -->
        <boolean name="stats" value="true"/>         <!-- AOVs inner_nodes, leaves, triangle_tests, iterations -->
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="45"/>
        <transform name="to_world">
            <lookat origin="5.5, 3.5, 6.5" target="0, 0.3, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$resx"/>
            <integer name="height" value="$resy"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <bsdf type="diffuse" id="grey"/>

    <!-- floor and back walls -->
    <shape type="rectangle">
        <transform name="to_world">
            <scale value="4"/>
            <rotate x="1" angle="-90"/>
            <translate y="-1"/>
        </transform>
        <ref id="grey"/>
    </shape>
    <shape type="rectangle">
        <transform name="to_world">
            <scale value="4"/>
            <translate z="-4" y="3"/>
        </transform>
        <ref id="grey"/>
    </shape>
    <shape type="rectangle">
        <transform name="to_world">
            <scale value="4"/>
            <rotate y="1" angle="90"/>
            <translate x="-4" y="3"/>
        </transform>
        <ref id="grey"/>
    </shape>

    <!-- a cube, a tilted cube and a stack of thin slabs: contact shadows and crevices for AO -->
    <shape type="cube">
        <ref id="grey"/>
    </shape>
    <shape type="cube">
        <transform name="to_world">
            <scale value="0.5"/>
            <rotate y="1" angle="30"/>
            <rotate x="1" angle="20"/>
            <translate x="-1.5" y="-0.35" z="2.0"/>
        </transform>
        <ref id="grey"/>
    </shape>
    <shape type="cube">
        <transform name="to_world">
            <scale x="1.2" y="0.06" z="0.8"/>
            <translate x="2.2" y="-0.94" z="-1.5"/>
        </transform>
        <ref id="grey"/>
    </shape>
    <shape type="cube">
        <transform name="to_world">
            <scale x="1.0" y="0.06" z="0.7"/>
            <rotate y="1" angle="12"/>
            <translate x="2.2" y="-0.80" z="-1.5"/>
        </transform>
        <ref id="grey"/>
    </shape>
    <shape type="cube">
        <transform name="to_world">
            <scale x="0.8" y="0.06" z="0.6"/>
            <rotate y="1" angle="24"/>
            <translate x="2.2" y="-0.66" z="-1.5"/>
        </transform>
        <ref id="grey"/>
    </shape>

    <emitter type="constant"/>
</scene>
