"""The scripted ALOHA expert's keyframe schedules (recipe ``docs/design/aloha_expert.md``).

Per task, per arm, a list of ``Keyframe(t, p, R, g)``: env step, tool-point position (m, world),
gripper orientation (3x3, world) and normalised gripper command (0 closed, 1 open), planned once at
the episode's first observation from the object poses. Also the geometry the Insertion closed loop
reads (peg tip, socket axis, the nominal in-hand tip offset). Positions in metres, angles in radians.
"""

from __future__ import annotations

import math

import numpy as np

from safecontract.sim_server.policies.aloha_kinematics import Keyframe, quat_to_mat, rot_x, rot_y, rot_z

# Rest heights of the object centres (objects spawn at z = 0.05 and drop within ~10 steps).
CUBE_Z = 0.02
PEG_GRASP_Z = 0.012
SOCKET_GRASP_Z = 0.025
SOCKET_REST_Z = 0.022
PEG_HALF_LENGTH = 0.06
SOCKET_HALF_LENGTH = 0.06

# TransferCube meeting point (both tool points) and Insertion socket hold point S.
MEET = np.array([0.0, 0.5, 0.25])
SOCKET_HOLD = np.array([-0.07, 0.5, 0.20])

# Orientation targets (recipe "Orientation targets").
R_RIGHT_PICK = rot_y(math.radians(-60.0)) @ rot_z(math.pi)  # points -x, 60 deg down, fingers along y
R_RIGHT_HANDOVER = rot_z(math.pi)  # horizontal, pointing -x
R_LEFT_HANDOVER = rot_x(math.radians(90.0))  # pointing +x, fingers open along world z
R_LEFT_PICK = rot_y(math.radians(60.0))  # pointing +x, 60 deg down


def transfer_cube_keys(home: dict[str, Keyframe], box: np.ndarray, base_y: float) -> dict[str, list[Keyframe]]:
    """Recipe "TransferCube schedule": right picks, both meet at MEET, left takes over.

    Two keyframes are added to the recipe's (steps 30 and 135, see ``in_plane``) so that every
    change of the gripper pitch happens with the tool point in the arm's base plane.
    """
    c = np.array([box[0], box[1], CUBE_Z])
    up = np.array([0.0, 0.0, 1.0])
    dx = np.array([1.0, 0.0, 0.0])
    lift = c + 0.03 * up
    right = [
        home["right"],
        in_plane(30, c + 0.08 * up, base_y, R_RIGHT_PICK, home["right"], 1.0, 60),
        Keyframe(60, c + 0.08 * up, R_RIGHT_PICK, 1.0),
        Keyframe(90, c, R_RIGHT_PICK, 1.0),
        Keyframe(110, c, R_RIGHT_PICK, 0.0),  # close (linear ramp 90 -> 110)
        Keyframe(120, lift, R_RIGHT_PICK, 0.0),
        # Back into the base plane, still pitched, half way to MEET; then pitch 60 -> 0 deg.
        Keyframe(135, np.array([0.5 * (lift[0] + MEET[0]), base_y, 0.5 * (lift[2] + MEET[2])]),
                 R_RIGHT_PICK, 0.0),
        Keyframe(150, MEET.copy(), R_RIGHT_HANDOVER, 0.0),
        Keyframe(200, MEET.copy(), R_RIGHT_HANDOVER, 0.0),
        Keyframe(215, MEET.copy(), R_RIGHT_HANDOVER, 1.0),  # release
        Keyframe(245, MEET + 0.10 * dx, R_RIGHT_HANDOVER, 1.0),  # retreat
    ]
    left = [
        home["left"],
        Keyframe(150, MEET - 0.10 * dx, R_LEFT_HANDOVER, 1.0),
        Keyframe(180, MEET.copy(), R_LEFT_HANDOVER, 1.0),
        Keyframe(200, MEET.copy(), R_LEFT_HANDOVER, 0.0),  # close on the cube's top/bottom
        Keyframe(245, MEET - 0.05 * dx, R_LEFT_HANDOVER, 0.0),
    ]
    return {"left": left, "right": right}

def insertion_keys(home: dict[str, Keyframe], peg: np.ndarray, socket: np.ndarray,
                    base_y: float) -> dict[str, list[Keyframe]]:
    """Recipe "Insertion schedule", open-loop part (steps 0-150) for both arms.

    A keyframe at step 30 is added per arm (see ``in_plane``): pitch down in the base plane first.
    """
    up = np.array([0.0, 0.0, 1.0])
    pg = np.array([peg[0], peg[1], PEG_GRASP_Z])
    sg = np.array([socket[0], socket[1], SOCKET_GRASP_Z])
    # Socket centre sits 3 mm below the left tool point when grasped (0.022 vs 0.025).
    s_hold_tcp = SOCKET_HOLD + np.array([0.0, 0.0, SOCKET_GRASP_Z - SOCKET_REST_Z])
    right = [
        home["right"],
        in_plane(30, pg + 0.08 * up, base_y, R_RIGHT_PICK, home["right"], 1.0, 60),
        Keyframe(60, pg + 0.08 * up, R_RIGHT_PICK, 1.0),
        Keyframe(90, pg, R_RIGHT_PICK, 1.0),
        Keyframe(110, pg, R_RIGHT_PICK, 0.0),
        Keyframe(120, pg + 0.03 * up, R_RIGHT_PICK, 0.0),
        Keyframe(150, right_prealign_tcp(), R_RIGHT_PICK, 0.0),
    ]
    left = [
        home["left"],
        in_plane(30, sg + 0.08 * up, base_y, R_LEFT_PICK, home["left"], 1.0, 60),
        Keyframe(60, sg + 0.08 * up, R_LEFT_PICK, 1.0),
        Keyframe(90, sg, R_LEFT_PICK, 1.0),
        Keyframe(110, sg, R_LEFT_PICK, 0.0),
        Keyframe(120, sg + 0.03 * up, R_LEFT_PICK, 0.0),
        Keyframe(150, s_hold_tcp, R_LEFT_PICK, 0.0),
    ]
    return {"left": left, "right": right}


def in_plane(t: int, target: np.ndarray, base_y: float, r: np.ndarray, start: Keyframe, g_next: float,
              t_next: int) -> Keyframe:
    """Keyframe at step t: the next target's x and z but the base plane's y, with the next orientation.

    Why: both arms' bases sit at y = base_y and all links lie in the plane through the waist axis.
    Pitching the gripper while the tool point is off that plane needs a yaw of the gripper relative
    to the arm plane, which only forearm_roll / wrist_rotate can make; when wrist_angle crosses 0
    (it does: home is -0.3 rad, a 60 deg downward pitch needs it positive) that yaw is reachable only
    by a ~pi roll flip (wrist singularity). Measured without these keyframes: forearm_roll and
    wrist_rotate swung by pi with 0.3-0.4 rad/step jumps and ran into the +-pi limits. Changing the
    pitch in the plane needs no yaw, and once pitched the lateral move needs only a small roll.
    g is interpolated linearly between ``start`` and the next keyframe (g_next at t_next).
    """
    u = (t - start.t) / (t_next - start.t)
    return Keyframe(t, np.array([target[0], base_y, target[2]]), r, start.g + u * (g_next - start.g))


def peg_tip(peg: np.ndarray) -> np.ndarray:
    """World position of the peg's end facing -x (towards the socket), from its pose (7,)."""
    axis = quat_to_mat(peg[3:7])[:, 0]
    if axis[0] > 0.0:
        axis = -axis
    return peg[0:3] + PEG_HALF_LENGTH * axis


def socket_axis(socket: np.ndarray) -> np.ndarray:
    """Unit socket axis pointing from its centre to the mouth that faces +x (towards the peg)."""
    axis = quat_to_mat(socket[3:7])[:, 0]
    return axis if axis[0] >= 0.0 else -axis


def right_prealign_tcp() -> np.ndarray:
    """Right tool point that puts the nominal peg tip 3 cm outside and 3 cm above the hold mouth."""
    tip = SOCKET_HOLD + np.array([SOCKET_HALF_LENGTH + 0.03, 0.0, 0.03])
    return tip - R_RIGHT_PICK @ NOMINAL_TIP_OFFSET_HAND


# Nominal peg tip relative to the right tool point: (-0.06, 0, -0.002) m in the world while the hand
# keeps R_RIGHT_PICK (peg centre 2 mm below the grasp point, tip half a peg length towards -x).
NOMINAL_TIP_OFFSET_HAND = R_RIGHT_PICK.T @ np.array([-PEG_HALF_LENGTH, 0.0, -0.002])
