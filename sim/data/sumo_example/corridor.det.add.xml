<?xml version="1.0" encoding="UTF-8"?>
<!-- Induction loops 15 m after each signalised intersection on every outbound lane (cvis imports them as loops;
     each becomes part of the RSU of the junction its edge leaves: rsu_I1, rsu_I2). -->
<additional>
    <inductionLoop id="d_I1I2_0" lane="I1I2_0" pos="15" period="60" file="corridor.det.out.xml"/>
    <inductionLoop id="d_I1I2_1" lane="I1I2_1" pos="15" period="60" file="corridor.det.out.xml"/>
    <inductionLoop id="d_I1W_0" lane="I1W_0" pos="15" period="60" file="corridor.det.out.xml"/>
    <inductionLoop id="d_I1W_1" lane="I1W_1" pos="15" period="60" file="corridor.det.out.xml"/>
    <inductionLoop id="d_I1N1_0" lane="I1N1_0" pos="15" period="60" file="corridor.det.out.xml"/>
    <inductionLoop id="d_I1S1_0" lane="I1S1_0" pos="15" period="60" file="corridor.det.out.xml"/>
    <inductionLoop id="d_I2E_0" lane="I2E_0" pos="15" period="60" file="corridor.det.out.xml"/>
    <inductionLoop id="d_I2E_1" lane="I2E_1" pos="15" period="60" file="corridor.det.out.xml"/>
    <inductionLoop id="d_I2I1_0" lane="I2I1_0" pos="15" period="60" file="corridor.det.out.xml"/>
    <inductionLoop id="d_I2I1_1" lane="I2I1_1" pos="15" period="60" file="corridor.det.out.xml"/>
    <inductionLoop id="d_I2N2_0" lane="I2N2_0" pos="15" period="60" file="corridor.det.out.xml"/>
    <inductionLoop id="d_I2S2_0" lane="I2S2_0" pos="15" period="60" file="corridor.det.out.xml"/>
</additional>
