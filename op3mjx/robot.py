"""Static facts about the ROBOTIS OP3 used across the package (see OP3_FACTS.md).

Joint order is the MJCF order of `op3mjx/assets/op3.xml`: the order of `qpos[7:]`, `qvel[6:]` and `ctrl`.
"""

import numpy as np

JOINT_NAMES = (
    "head_pan", "head_tilt",
    "l_sho_pitch", "l_sho_roll", "l_el",
    "r_sho_pitch", "r_sho_roll", "r_el",
    "l_hip_yaw", "l_hip_roll", "l_hip_pitch", "l_knee", "l_ank_pitch", "l_ank_roll",
    "r_hip_yaw", "r_hip_roll", "r_hip_pitch", "r_knee", "r_ank_pitch", "r_ank_roll",
)
NUM_JOINTS = len(JOINT_NAMES)
JOINT_INDEX = {name: i for i, name in enumerate(JOINT_NAMES)}

# Leg joints of one side in IK order: yaw, roll, pitch, knee, ankle pitch, ankle roll.
LEG_JOINTS = ("hip_yaw", "hip_roll", "hip_pitch", "knee", "ank_pitch", "ank_roll")
LEFT_LEG = tuple(JOINT_INDEX["l_" + j] for j in LEG_JOINTS)
RIGHT_LEG = tuple(JOINT_INDEX["r_" + j] for j in LEG_JOINTS)

# MuJoCo joint angle = canonical angle x sign (OP3_FACTS section 6).
LEG_SIGN_LEFT = np.array([-1.0, -1.0, +1.0, +1.0, -1.0, +1.0])
LEG_SIGN_RIGHT = np.array([-1.0, -1.0, -1.0, -1.0, +1.0, +1.0])

# Joint ranges in MuJoCo sign, rad (OP3_FACTS section 4, from op3_kinematics_dynamics).
_PI = np.pi
JOINT_RANGE = {
    "head_pan": (-0.5 * _PI, 0.5 * _PI), "head_tilt": (-0.5 * _PI, 0.5 * _PI),
    "l_sho_pitch": (-0.5 * _PI, 0.5 * _PI), "r_sho_pitch": (-0.5 * _PI, 0.5 * _PI),
    "l_sho_roll": (-0.3 * _PI, 0.5 * _PI), "r_sho_roll": (-0.5 * _PI, 0.3 * _PI),
    "l_el": (-0.5 * _PI, 0.5 * _PI), "r_el": (-0.5 * _PI, 0.5 * _PI),
    "l_hip_yaw": (-0.45 * _PI, 0.45 * _PI), "r_hip_yaw": (-0.45 * _PI, 0.45 * _PI),
    "l_hip_roll": (-0.3 * _PI, 0.3 * _PI), "r_hip_roll": (-0.3 * _PI, 0.3 * _PI),
    "l_hip_pitch": (-0.4 * _PI, 0.4 * _PI), "r_hip_pitch": (-0.4 * _PI, 0.4 * _PI),
    "l_knee": (-0.1 * _PI, 0.7 * _PI), "r_knee": (-0.7 * _PI, 0.1 * _PI),
    "l_ank_pitch": (-0.45 * _PI, 0.45 * _PI), "r_ank_pitch": (-0.45 * _PI, 0.45 * _PI),
    "l_ank_roll": (-0.45 * _PI, 0.45 * _PI), "r_ank_roll": (-0.45 * _PI, 0.45 * _PI),
}

# Leg geometry (m): hip centre in body_link frame, link lengths (OP3_FACTS sections 3, 8.6).
HIP_CENTRE_LEFT = np.array([0.0, 0.035, -0.0285])
HIP_CENTRE_RIGHT = np.array([0.0, -0.035, -0.0285])
THIGH_OFFSET_X = 0.0001
THIGH_LENGTH = 0.11015
CALF_LENGTH = 0.110
ANKLE_TO_SOLE = 0.0305
LEG_LENGTH = THIGH_LENGTH + CALF_LENGTH + ANKLE_TO_SOLE  # 0.25065, hip centre to sole

