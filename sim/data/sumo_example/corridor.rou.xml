<?xml version="1.0" encoding="UTF-8"?>
<!-- Flows for 60 s: through traffic both ways, left turns that need a lane change (they depart in the right lane),
     right turns from and into the side streets. The car is the cvis simulated car (length 4.586 m, width 1.8 m). -->
<routes>
    <vType id="car" vClass="passenger" length="4.586" width="1.8" minGap="2.0" accel="2.6" decel="4.5" sigma="0.5"
           maxSpeed="16.0"/>
    <route id="r_we" edges="WI1 I1I2 I2E"/>
    <route id="r_wn2" edges="WI1 I1I2 I2N2"/>
    <route id="r_ew" edges="EI2 I2I1 I1W"/>
    <route id="r_es1" edges="EI2 I2I1 I1S1"/>
    <route id="r_s1e" edges="S1I1 I1I2 I2E"/>
    <route id="r_n2w" edges="N2I2 I2I1 I1W"/>
    <flow id="we" type="car" route="r_we" begin="0" end="60" period="4" departLane="random" departSpeed="max"/>
    <flow id="ew" type="car" route="r_ew" begin="0" end="60" period="5" departLane="random" departSpeed="max"/>
    <flow id="wn2" type="car" route="r_wn2" begin="1" end="60" period="10" departLane="0" departSpeed="max"/>
    <flow id="es1" type="car" route="r_es1" begin="2" end="60" period="12" departLane="0" departSpeed="max"/>
    <flow id="s1e" type="car" route="r_s1e" begin="3" end="60" period="12" departLane="0" departSpeed="max"/>
    <flow id="n2w" type="car" route="r_n2w" begin="5" end="60" period="15" departLane="0" departSpeed="max"/>
</routes>
