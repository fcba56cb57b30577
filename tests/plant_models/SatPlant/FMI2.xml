<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="2.0"
  modelName="SatPlant"
  description="Linear plant with up to 4 states, one saturating actuator, one disturbance, two outputs with additive sensor-fault inputs (masfdi test plant)"
  generationTool="masfdi tests (Reference FMUs framework)"
  guid="{6f0b8a3e-4b7a-4c55-9a51-5a7b1c0d2e11}"
  numberOfEventIndicators="0">

  <ModelExchange modelIdentifier="SatPlant" canNotUseMemoryManagementFunctions="true" canGetAndSetFMUstate="true" canSerializeFMUstate="true" providesDirectionalDerivative="true"/>

  <CoSimulation modelIdentifier="SatPlant" canHandleVariableCommunicationStepSize="true" canNotUseMemoryManagementFunctions="true" canGetAndSetFMUstate="true" canSerializeFMUstate="true"/>

  <LogCategories>
    <Category name="logEvents" description="Log events"/>
    <Category name="logStatusError" description="Log error messages"/>
  </LogCategories>

  <DefaultExperiment startTime="0" stopTime="10" stepSize="1e-2"/>

  <ModelVariables>
    <ScalarVariable name="time" valueReference="0" causality="independent" variability="continuous" description="Simulation time">
      <Real/>
    </ScalarVariable>
    <ScalarVariable name="x[1]" valueReference="1" causality="local" variability="continuous" initial="exact" description="state 1">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="x[2]" valueReference="2" causality="local" variability="continuous" initial="exact" description="state 2">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="x[3]" valueReference="3" causality="local" variability="continuous" initial="exact" description="state 3">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="x[4]" valueReference="4" causality="local" variability="continuous" initial="exact" description="state 4">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="der(x[1])" valueReference="5" causality="local" variability="continuous" initial="calculated" description="derivative of state 1">
      <Real derivative="2"/>
    </ScalarVariable>
    <ScalarVariable name="der(x[2])" valueReference="6" causality="local" variability="continuous" initial="calculated" description="derivative of state 2">
      <Real derivative="3"/>
    </ScalarVariable>
    <ScalarVariable name="der(x[3])" valueReference="7" causality="local" variability="continuous" initial="calculated" description="derivative of state 3">
      <Real derivative="4"/>
    </ScalarVariable>
    <ScalarVariable name="der(x[4])" valueReference="8" causality="local" variability="continuous" initial="calculated" description="derivative of state 4">
      <Real derivative="5"/>
    </ScalarVariable>
    <ScalarVariable name="u" valueReference="9" causality="input" variability="continuous" description="actuator command (saturated at +-u_max before it acts)">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="d" valueReference="10" causality="input" variability="continuous" description="disturbance">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="fs[1]" valueReference="11" causality="input" variability="continuous" description="additive sensor fault on y[1]">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="fs[2]" valueReference="12" causality="input" variability="continuous" description="additive sensor fault on y[2]">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="y[1]" valueReference="13" causality="output" variability="continuous" initial="calculated" description="measured output 1">
      <Real/>
    </ScalarVariable>
    <ScalarVariable name="y[2]" valueReference="14" causality="output" variability="continuous" initial="calculated" description="measured output 2">
      <Real/>
    </ScalarVariable>
    <ScalarVariable name="A[1,1]" valueReference="15" causality="parameter" variability="fixed" initial="exact" description="state matrix">
      <Real start="-1.0"/>
    </ScalarVariable>
    <ScalarVariable name="A[1,2]" valueReference="16" causality="parameter" variability="fixed" initial="exact" description="state matrix">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="A[1,3]" valueReference="17" causality="parameter" variability="fixed" initial="exact" description="state matrix">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="A[1,4]" valueReference="18" causality="parameter" variability="fixed" initial="exact" description="state matrix">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="A[2,1]" valueReference="19" causality="parameter" variability="fixed" initial="exact" description="state matrix">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="A[2,2]" valueReference="20" causality="parameter" variability="fixed" initial="exact" description="state matrix">
      <Real start="-1.0"/>
    </ScalarVariable>
    <ScalarVariable name="A[2,3]" valueReference="21" causality="parameter" variability="fixed" initial="exact" description="state matrix">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="A[2,4]" valueReference="22" causality="parameter" variability="fixed" initial="exact" description="state matrix">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="A[3,1]" valueReference="23" causality="parameter" variability="fixed" initial="exact" description="state matrix">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="A[3,2]" valueReference="24" causality="parameter" variability="fixed" initial="exact" description="state matrix">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="A[3,3]" valueReference="25" causality="parameter" variability="fixed" initial="exact" description="state matrix">
      <Real start="-1.0"/>
    </ScalarVariable>
    <ScalarVariable name="A[3,4]" valueReference="26" causality="parameter" variability="fixed" initial="exact" description="state matrix">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="A[4,1]" valueReference="27" causality="parameter" variability="fixed" initial="exact" description="state matrix">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="A[4,2]" valueReference="28" causality="parameter" variability="fixed" initial="exact" description="state matrix">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="A[4,3]" valueReference="29" causality="parameter" variability="fixed" initial="exact" description="state matrix">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="A[4,4]" valueReference="30" causality="parameter" variability="fixed" initial="exact" description="state matrix">
      <Real start="-1.0"/>
    </ScalarVariable>
    <ScalarVariable name="B[1]" valueReference="31" causality="parameter" variability="fixed" initial="exact" description="actuator input column">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="B[2]" valueReference="32" causality="parameter" variability="fixed" initial="exact" description="actuator input column">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="B[3]" valueReference="33" causality="parameter" variability="fixed" initial="exact" description="actuator input column">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="B[4]" valueReference="34" causality="parameter" variability="fixed" initial="exact" description="actuator input column">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="Bd[1]" valueReference="35" causality="parameter" variability="fixed" initial="exact" description="disturbance input column">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="Bd[2]" valueReference="36" causality="parameter" variability="fixed" initial="exact" description="disturbance input column">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="Bd[3]" valueReference="37" causality="parameter" variability="fixed" initial="exact" description="disturbance input column">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="Bd[4]" valueReference="38" causality="parameter" variability="fixed" initial="exact" description="disturbance input column">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="C[1,1]" valueReference="39" causality="parameter" variability="fixed" initial="exact" description="output matrix">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="C[1,2]" valueReference="40" causality="parameter" variability="fixed" initial="exact" description="output matrix">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="C[1,3]" valueReference="41" causality="parameter" variability="fixed" initial="exact" description="output matrix">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="C[1,4]" valueReference="42" causality="parameter" variability="fixed" initial="exact" description="output matrix">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="C[2,1]" valueReference="43" causality="parameter" variability="fixed" initial="exact" description="output matrix">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="C[2,2]" valueReference="44" causality="parameter" variability="fixed" initial="exact" description="output matrix">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="C[2,3]" valueReference="45" causality="parameter" variability="fixed" initial="exact" description="output matrix">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="C[2,4]" valueReference="46" causality="parameter" variability="fixed" initial="exact" description="output matrix">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="Dd[1]" valueReference="47" causality="parameter" variability="fixed" initial="exact" description="disturbance feedthrough">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="Dd[2]" valueReference="48" causality="parameter" variability="fixed" initial="exact" description="disturbance feedthrough">
      <Real start="0.0"/>
    </ScalarVariable>
    <ScalarVariable name="u_max" valueReference="49" causality="parameter" variability="fixed" initial="exact" description="actuator saturation limit: the actuator acts with max(-u_max, min(u_max, u))">
      <Real start="1e+300"/>
    </ScalarVariable>
  </ModelVariables>

  <ModelStructure>
    <Outputs>
      <Unknown index="14"/>
      <Unknown index="15"/>
    </Outputs>
    <Derivatives>
      <Unknown index="6"/>
      <Unknown index="7"/>
      <Unknown index="8"/>
      <Unknown index="9"/>
    </Derivatives>
    <InitialUnknowns>
      <Unknown index="6"/>
      <Unknown index="7"/>
      <Unknown index="8"/>
      <Unknown index="9"/>
      <Unknown index="14"/>
      <Unknown index="15"/>
    </InitialUnknowns>
  </ModelStructure>

</fmiModelDescription>
