<!-- The default simulation scene: the WAM on a pedestal, a floor, lights.
     The arm is included from the one model file (paths are relative to this
     file); its root stays at the world origin, the top of the mounting plate,
     so MuJoCo's world frame is Pinocchio's. Units: m, kg. -->
<mujoco model="wam7_on_stand">
  <include file="../../../wamctl/model/wam7.xml"/>
  <visual>
    <headlight ambient="0.3 0.3 0.3" diffuse="0.5 0.5 0.5"/>
    <global offwidth="1280" offheight="720"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.25 0.27 0.30" rgb2="0.32 0.34 0.37"
             width="512" height="512"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.1"/>
  </asset>
  <worldbody>
    <light name="key" pos="1.5 -1.5 3.0" dir="-0.5 0.5 -1" diffuse="0.7 0.7 0.7"/>
    <!-- The pedestal under the mounting plate (0.8 m tall, like a lab stand);
         contype 1 so a falling arm or ball hits it. -->
    <geom name="stand" type="box" pos="0 0 -0.4" size="0.15 0.15 0.4"
          rgba="0.35 0.35 0.38 1" contype="1" conaffinity="1"/>
    <geom name="floor" type="plane" pos="0 0 -0.8" size="3 3 0.05" material="grid"
          contype="1" conaffinity="1"/>
  </worldbody>
</mujoco>
