"""The Barrett WAM 7-DOF (wrist) as numbers: kinematics, inertials, limits, gains.

Everything here is quoted from Barrett's libbarrett configuration ``wam7w.conf``
and the WAM user's manual (see ``docs``/closing notes for the sources); the MJCF
model ``wamctl/model/wam7.xml`` is generated from these tables by
``tools/gen_wam_model.py`` and is the single source of truth for both MuJoCo and
Pinocchio.

Conventions
-----------
Standard (Spong) DH: ``T_{i-1,i} = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)`` with no
joint offsets. Link inertials are given in DH frame *i*. Units: m, kg, kg m^2,
rad, rad/s, N m.
"""
from __future__ import annotations

import math

import numpy as np

N_JOINTS = 7
JOINT_NAMES = tuple(f"j{i}" for i in range(1, N_JOINTS + 1))

#: Standard DH table (alpha [rad], a [m], d [m]) per joint, libbarrett ``wam7w``.
DH_ALPHA = np.array([-math.pi / 2, math.pi / 2, -math.pi / 2, math.pi / 2,
                     -math.pi / 2, math.pi / 2, 0.0])
DH_A = np.array([0.0, 0.0, 0.045, -0.045, 0.0, 0.0, 0.0])
DH_D = np.array([0.0, 0.0, 0.55, 0.0, 0.30, 0.0, 0.0609])

#: Height of the shoulder (J1/J2 axes intersection, DH frame 0) above the
#: mounting plate [m]. The model's root body sits at the plate, at the origin.
SHOULDER_HEIGHT = 0.346

#: Link masses [kg], "inertial specifications Sept 2008" (libbarrett wam7w).
LINK_MASS = np.array([10.7677, 3.8749, 1.8023, 2.17266212, 0.35655692,
                      0.40915886, 0.07548270])
#: Link centres of mass [m] in DH frame i, shape (7, 3).
LINK_COM = np.array([
    [-0.00443, 0.12189, -0.00066],
    [-0.00237, 0.03106, 0.01542],
    [-0.03826, 0.20751, 0.00003],
    [0.00553408, 0.00006822, 0.11927695],
    [0.00005483, 0.02886286, 0.00148493],
    [-0.00005923, -0.01686123, 0.02419052],
    [0.00014836, 0.00007252, -0.00335185],
])
#: Link inertia about the COM in DH frame i [kg m^2]: (Ixx, Iyy, Izz, Ixy, Ixz, Iyz).
LINK_INERTIA = np.array([
    [0.13488033, 0.11328369, 0.09046330, -0.00213041, -0.00012485, 0.00068555],
    [0.02140958, 0.01377875, 0.01558906, 0.00027172, 0.00002461, -0.00181920],
    [0.05911077, 0.00324550, 0.05927043, -0.00249612, 0.00000738, -0.00001767],
    [0.01067491, 0.01058659, 0.00282036, 0.00004503, -0.00135557, -0.00011002],
    [0.00037112, 0.00019434, 0.00038209, -0.00000008, -0.00000003, -0.00001613],
    [0.00054889, 0.00023846, 0.00045133, 0.00000019, -0.00000010, -0.00004430],
    [0.00003911, 0.00003877, 0.00007614, 0.00000019, 0.0, 0.0],
])

#: Cable-drive transmission ratios N_i (motor turns per joint turn), WAM user's
#: manual (Barrett document D1001, Table 8 "Arm Transmission Ratios"); J2/J3 and
#: J5/J6 are cable differentials with the extra ratios n3 = 1.68 and n6 = 1.
TRANSMISSION_RATIO = np.array([42.0, 28.25, 28.25, 18.0, 9.48, 9.48, 14.93])

#: Reflected rotor inertia (MuJoCo ``armature``) [kg m^2]: N_i^2 J_rotor. Barrett
#: publishes neither the rotor inertias nor an identified armature, and no public
#: identification of the WAM that reports one was found; these are N_i^2 times a
#: rotor inertia of ~6e-5 (J1), ~1.4e-4 (J2-J4, the larger shoulder motors),
#: ~1.8e-5 (J5, J6) and ~1.8e-6 kg m^2 (J7). They matter for simulation stability
#: (the bare wrist inertia about J7 is only 7.6e-5 kg m^2) and are in the model
#: Pinocchio reads, so the controller's mass matrix includes them.
ARMATURE = np.array([0.11, 0.11, 0.11, 0.034, 0.0016, 0.0016, 0.0004])

#: Viscous joint friction b_i [N m s/rad] (MuJoCo ``damping``): tau_f = -b_i dq_i.
#: The nominal joint damping of the public MuJoCo model of the IAS lab's WAM that
#: Muratore et al. use for sim-to-real ball-in-a-cup (SimuRLacra,
#: ``WAMSim.get_nominal_domain_param``: ``joint_i_damping = 0.05``; BayRn, RA-L 2021,
#: and NPDR, CoRL 2021, randomise and infer it around this value on the real arm).
DAMPING = np.array([0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05])
#: Coulomb (dry) joint friction [N m] (MuJoCo ``frictionloss``: a friction
#: constraint that also holds the joint at rest below this torque, i.e. stiction).
#: The same model's joint default, ``frictionloss=".1"`` on every WAM joint
#: (SimuRLacra ``wam_7dof_bic.xml``). Its domain parameter ``joint_i_dryfriction``
#: is 0.4 nominally, but that is randomised for sim-to-real, not identified, and on
#: J7 (2 N m limit, SL's Kp = 2.5 N m/rad) it would leave 0.16 rad of tracking
#: error: no WAM learns Ball-in-a-Cup with a wrist like that. No public per-joint
#: identification of the WAM's friction was found (Pineda Rico et al., SIMULTECH
#: 2012, identify one, but their table could not be read).
FRICTION = np.array([0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1])
#: How hard MuJoCo's dry-friction constraint is (``solreffriction`` time constant [s]
#: and damping ratio, ``solimpfriction``). MuJoCo's dry friction is a soft constraint;
#: with its default softness (0.02 s, impedance 0.9-0.95) the light wrist crept 0.3 rad
#: in 0.5 s under 80 % of its friction torque, i.e. no stiction at all. Two physics
#: steps of 1 ms and an impedance of 0.99 bring that creep to ~3 mrad while the torque
#: beyond the threshold still accelerates the joint freely (tests/test_model.py).
FRICTION_SOLREF = (0.002, 1.0)
FRICTION_SOLIMP = (0.99, 0.999, 0.001)

#: Mechanical joint stops [rad] (WAM user's manual, Table 6).
JOINT_LOWER = np.array([-2.6, -2.0, -2.8, -0.9, -4.76, -1.6, -3.0])
JOINT_UPPER = np.array([2.6, 2.0, 2.8, 3.1, 1.24, 1.6, 3.0])

#: Joint torque limits [N m]: the safety layer's hard limit. Every command
#: inside this box is delivered unchanged by the WAM's pucks: a joint torque
#: reaches motor i as IPNM_i (J2MT tau)_i puck units, which must stay within
#: the packed ±8191 and below the safety puck's torque fault TL2 (8100 units at
#: libbarrett's 3 N m x IPNM 2700), and the shoulder's J2/J3 (motors 2, 3) and
#: the wrist's J5/J6 (motors 5, 6) share their motors through the
#: differentials. With Barrett's published IPNM (2700, 2562, 2562, 2700, 4961,
#: 4961, 4961) the IAS/ALR labs' ball-in-a-cup limits (150, 125, 40, 60, 5, 5, 2;
#: fancy_gym, SimuRLacra) do not fit: J1 can get 126.0, J4 54.0, and the corner
#: (125, 40) of J2/J3 would be delivered as (119.2, 36.6). So J1 and J4 are
#: capped at their motors' bound; J2, which carries the arm's weight, keeps the
#: labs' 125 and J3 gets what motors 2 and 3 have left at that corner, 31.9
#: (a ball-in-a-cup rollout uses under 1 N m of J3); the wrist keeps the labs'
#: values (a fifth of what its pucks deliver). The CAN backend checks this box
#: against what the pucks report at start-up and refuses to drive an arm that
#: cannot deliver it (``wamctl.drivers.can.host.limits``). The MuJoCo motors'
#: ctrlrange is generated from it.
TORQUE_LIMIT = np.array([126.0, 125.0, 31.9, 54.0, 5.0, 5.0, 2.0])

#: Software velocity limit [rad/s]. Barrett documents none per joint (the
#: safety puck watches the elbow's Cartesian speed); these bound what the
#: ball-in-a-cup swing needs with margin.
VELOCITY_LIMIT = np.array([4.0, 4.0, 6.0, 6.0, 10.0, 10.0, 12.0])

#: Torque-rate limit [N m/s]: no command may change faster (a 2 ms tick may
#: move J1 by at most 10 N m). Catches controller glitches and jumps.
TORQUE_RATE_LIMIT = np.array([5000.0, 5000.0, 2500.0, 2500.0, 500.0, 500.0, 250.0])

#: Safety margin inside the joint stops [rad].
POSITION_MARGIN = 0.05

#: Joint PD gains of the SL/robcom WAM controller used for ball-in-a-cup by the
#: IAS lab (also in fancy_gym / SimuRLacra), Kp [N m/rad] and Kd [N m s/rad].
#: libbarrett's own joint-position gains (wam7w.conf) are stiffer:
#: Kp (900, 2500, 600, 500, 50, 50, 8), Kd (10, 20, 5, 2, 0.5, 0.5, 0.05).
KP_SL = np.array([200.0, 300.0, 100.0, 100.0, 10.0, 10.0, 2.5])
KD_SL = np.array([7.0, 15.0, 5.0, 2.5, 0.3, 0.3, 0.05])
KP_LIBBARRETT = np.array([900.0, 2500.0, 600.0, 500.0, 50.0, 50.0, 8.0])
KD_LIBBARRETT = np.array([10.0, 20.0, 5.0, 2.0, 0.5, 0.5, 0.05])

#: Damping-stop gain [N m s/rad]: tau = g(q) - K_stop * dq. Each joint's braking
#: time constant M_jj / K_stop stays at several 2 ms ticks (the light wrist:
#: M_66 ~ 2.4e-3 kg m^2, so 0.5 gives ~5 ms), so the stop is well damped in
#: discrete time and its own torque stays inside the torque-rate limits.
KD_STOP = np.array([20.0, 20.0, 10.0, 10.0, 0.5, 0.5, 0.05])

#: libbarrett's home (zeroing) pose [rad], wam7w zerocal.
HOME = np.array([0.0, -2.0, 0.0, 3.13, 0.0, 0.0, 0.0])
#: The ball-in-a-cup start pose used by the public WAM simulations [rad].
START = np.array([0.0, 0.5876, 0.0, 1.36, 0.0, -0.3207, -1.57])

#: Ruckig limits for point-to-point moves (jerk-limited): rad/s, rad/s^2, rad/s^3.
MOVE_VELOCITY = np.array([1.0, 1.0, 1.5, 1.5, 2.0, 2.0, 2.0])
MOVE_ACCELERATION = np.array([2.0, 2.0, 3.0, 3.0, 5.0, 5.0, 5.0])
MOVE_JERK = np.array([20.0, 20.0, 30.0, 30.0, 50.0, 50.0, 50.0])
