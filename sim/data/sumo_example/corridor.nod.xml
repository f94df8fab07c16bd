<?xml version="1.0" encoding="UTF-8"?>
<!-- cvis SUMO example: a two-intersection corridor (x east, y north, metres). Build: netconvert -c corridor.netccfg -->
<nodes>
    <node id="W" x="-150.0" y="0.0" type="priority"/>
    <node id="I1" x="0.0" y="0.0" type="traffic_light"/>
    <node id="I2" x="200.0" y="0.0" type="traffic_light"/>
    <node id="E" x="350.0" y="0.0" type="priority"/>
    <node id="N1" x="0.0" y="120.0" type="priority"/>
    <node id="S1" x="0.0" y="-120.0" type="priority"/>
    <node id="N2" x="200.0" y="120.0" type="priority"/>
    <node id="S2" x="200.0" y="-120.0" type="priority"/>
</nodes>
