<?xml version="1.0"?>
<!--
  dualnav truth plant: a point mass with no aerodynamics, no engines and no ground contacts,
  flown only by three external forces in the LOCAL frame (north, east, down) at the CG.
  sim/jsbsim_plant.py commands external_reactions/{north,east,down}/magnitude in lbf every
  JSBSim step; see its module docstring for the equations.

  The planet is a sphere (radius = WGS84 semi-major axis) that does not rotate, with central
  gravity (J2 = 0): no centrifugal or Coriolis terms exist, ECI = ECEF, and the only
  field to cancel is GM r / |r|^3, which the plant does exactly from the ECEF position.
  JSBSim's latitude/longitude/altitude are therefore spherical, not WGS84: the truth is the
  flat local NED frame of the plant, not JSBSim's geodetic output.
-->
<fdm_config name="pointmass" version="2.0" release="PRODUCTION">

  <fileheader>
    <author>dualnav</author>
    <filecreationdate>2025-01-01</filecreationdate>
    <version>1.0</version>
    <description>Point mass flown by three local-NED external forces (dualnav truth plant).</description>
  </fileheader>

  <planet name="dualnav-sphere">
    <semimajor_axis unit="M">6378137.0</semimajor_axis>
    <semiminor_axis unit="M">6378137.0</semiminor_axis>
    <rotation_rate unit="RAD/SEC">0.0</rotation_rate>
    <GM unit="FT3/SEC2">14.0764417572E15</GM>
    <J2>0.0</J2>
  </planet>

  <metrics>
    <wingarea unit="FT2">1.0</wingarea>
    <wingspan unit="FT">1.0</wingspan>
    <chord unit="FT">1.0</chord>
    <htailarea unit="FT2">0.0</htailarea>
    <htailarm unit="FT">0.0</htailarm>
    <vtailarea unit="FT2">0.0</vtailarea>
    <vtailarm unit="FT">0.0</vtailarm>
    <location name="AERORP" unit="M"> <x>0.0</x> <y>0.0</y> <z>0.0</z> </location>
    <location name="EYEPOINT" unit="M"> <x>0.0</x> <y>0.0</y> <z>0.0</z> </location>
    <location name="VRP" unit="M"> <x>0.0</x> <y>0.0</y> <z>0.0</z> </location>
  </metrics>

  <!-- All of the mass is the point mass "vehicle"; the plant overwrites its weight at run time
       (inertia/pointmass-weight-lbs[0]) from its mass_kg argument. -->
  <mass_balance>
    <ixx unit="KG*M2">1.0</ixx>
    <iyy unit="KG*M2">1.0</iyy>
    <izz unit="KG*M2">1.0</izz>
    <ixy unit="KG*M2">0.0</ixy>
    <ixz unit="KG*M2">0.0</ixz>
    <iyz unit="KG*M2">0.0</iyz>
    <emptywt unit="KG">0.0</emptywt>
    <location name="CG" unit="M"> <x>0.0</x> <y>0.0</y> <z>0.0</z> </location>
    <pointmass name="vehicle">
      <weight unit="KG">5.0</weight>
      <location unit="M"> <x>0.0</x> <y>0.0</y> <z>0.0</z> </location>
    </pointmass>
  </mass_balance>

  <ground_reactions/>

  <propulsion/>

  <external_reactions>
    <force name="north" frame="LOCAL">
      <location unit="M"> <x>0.0</x> <y>0.0</y> <z>0.0</z> </location>
      <direction> <x>1.0</x> <y>0.0</y> <z>0.0</z> </direction>
    </force>
    <force name="east" frame="LOCAL">
      <location unit="M"> <x>0.0</x> <y>0.0</y> <z>0.0</z> </location>
      <direction> <x>0.0</x> <y>1.0</y> <z>0.0</z> </direction>
    </force>
    <force name="down" frame="LOCAL">
      <location unit="M"> <x>0.0</x> <y>0.0</y> <z>0.0</z> </location>
      <direction> <x>0.0</x> <y>0.0</y> <z>1.0</z> </direction>
    </force>
  </external_reactions>

  <aerodynamics/>

</fdm_config>
