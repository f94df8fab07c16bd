<?xml version="1.0" encoding="UTF-8"?>
<!-- cvis SUMO example: two-lane main road W - I1 - I2 - E, one-lane side streets; 50 km/h. -->
<edges>
    <edge id="WI1" from="W" to="I1" numLanes="2" speed="13.89"/>
    <edge id="I1W" from="I1" to="W" numLanes="2" speed="13.89"/>
    <edge id="I1I2" from="I1" to="I2" numLanes="2" speed="13.89"/>
    <edge id="I2I1" from="I2" to="I1" numLanes="2" speed="13.89"/>
    <edge id="I2E" from="I2" to="E" numLanes="2" speed="13.89"/>
    <edge id="EI2" from="E" to="I2" numLanes="2" speed="13.89"/>
    <edge id="N1I1" from="N1" to="I1" numLanes="1" speed="13.89"/>
    <edge id="I1N1" from="I1" to="N1" numLanes="1" speed="13.89"/>
    <edge id="S1I1" from="S1" to="I1" numLanes="1" speed="13.89"/>
    <edge id="I1S1" from="I1" to="S1" numLanes="1" speed="13.89"/>
    <edge id="N2I2" from="N2" to="I2" numLanes="1" speed="13.89"/>
    <edge id="I2N2" from="I2" to="N2" numLanes="1" speed="13.89"/>
    <edge id="S2I2" from="S2" to="I2" numLanes="1" speed="13.89"/>
    <edge id="I2S2" from="I2" to="S2" numLanes="1" speed="13.89"/>
</edges>
