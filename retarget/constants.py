"""Names of the Adroit hand's joints, sites and bodies, defined once.

Every index array in `dhoi_bench.retarget` is derived from these names through the compiled model
(`model.joint(name)`, `model.site(name)`), never from literal numbers. The names were checked against the
`adroit_relocate.xml` shipped in `gymnasium_robotics/envs/assets/adroit_hand/` (gymnasium-robotics 1.4).

Glossary: T frames, K = 21 MANO keypoints (common order), J = 30 actuated joints.
"""
from __future__ import annotations

#: The 6 arm joints (slides then hinges) of the floating forearm.
ARM_JOINTS: tuple[str, ...] = ("ARTx", "ARTy", "ARTz", "ARRx", "ARRy", "ARRz")
#: Ranges of the floating base [m, rad], replacing the stock DAPG ranges (ARTx +-0.25, ARTy 0..0.2, ARTz -0.3..0.5,
#: ARRx/y/z +-0.75) in the one hand model that both the IK and the simulated scene compile (`adroit.hand_mjcf`).
#: Wider than ViViDex's (ARTy +-0.2, ARRx/y +-1.75, ARRz +-2.5) because side grasps need it: with the stock
#: ranges the built-in sugar box, mustard, cracker box and clamp references sit on ARTx +0.25 / ARRz +0.75 in
#: every frame, and the start randomisation (+-15 deg yaw, +-3.75 cm) and the line to the goal ask for more;
#: the slides span the goal box (x -0.3..0.1, y +-0.15, z 0.15..0.25 m) from any built-in grasp, the rotations
#: any approach direction.
ARM_RANGES: dict[str, tuple[float, float]] = {
    "ARTx": (-0.6, 0.6), "ARTy": (-0.5, 0.5), "ARTz": (-0.3, 0.9),
    "ARRx": (-1.75, 1.75), "ARRy": (-1.75, 1.75), "ARRz": (-3.14159, 3.14159),
}
#: The fixed tendons that couple each finger's distal joint J0 to its middle joint J1 (FF, MF, RF, LF): in the
#: MJCF `coef0 * J0 + coef1 * J1` is held within +-0.001 (coef0 = 0.00705, coef1 = -0.00805), i.e.
#: J0 = 1.142 J1 within +-0.14 rad.
COUPLING_TENDONS: tuple[str, ...] = ("T_FFJ1c", "T_MFJ1c", "T_RFJ1c", "T_LFJ1c")
#: The 2 wrist joints.
WRIST_JOINTS: tuple[str, ...] = ("WRJ1", "WRJ0")
#: The 22 finger joints: FF/MF/RF 4 each, LF 5, TH 5.
FINGER_JOINTS: tuple[str, ...] = (
    "FFJ3", "FFJ2", "FFJ1", "FFJ0",
    "MFJ3", "MFJ2", "MFJ1", "MFJ0",
    "RFJ3", "RFJ2", "RFJ1", "RFJ0",
    "LFJ4", "LFJ3", "LFJ2", "LFJ1", "LFJ0",
    "THJ4", "THJ3", "THJ2", "THJ1", "THJ0",
)
#: All 30 actuated joints in qpos order of the hand-only model (robot_qpos columns follow this order).
ADROIT_JOINTS: tuple[str, ...] = ARM_JOINTS + WRIST_JOINTS + FINGER_JOINTS
N_JOINTS: int = len(ADROIT_JOINTS)  # 30

#: Fingertip sites in the order thumb, index, middle, ring, little (MANO tip order T, I, M, R, L).
TIP_SITES: tuple[str, ...] = ("S_thtip", "S_fftip", "S_mftip", "S_rftip", "S_lftip")
#: The palm site used for the robot keypoints (grasp centre, 5 cm in front of the palm surface).
PALM_SITE: str = "S_grasp"
#: robot_keypoints (T, 6, 3) rows: palm then the 5 tips.
ROBOT_KEYPOINT_SITES: tuple[str, ...] = (PALM_SITE,) + TIP_SITES
#: The body whose pose the palm FrameTask drives.
PALM_BODY: str = "palm"

#: Names of the 21 MANO keypoints in the common order.
MANO_KEYPOINT_NAMES: tuple[str, ...] = (
    "wrist",
    "thumb1", "thumb2", "thumb3", "thumb4",
    "index1", "index2", "index3", "index4",
    "middle1", "middle2", "middle3", "middle4",
    "ring1", "ring2", "ring3", "ring4",
    "little1", "little2", "little3", "little4",
)
N_KEYPOINTS: int = 21

#: The Adroit analogue of each MANO keypoint: ("body", name) = the body origin (joint location),
#: ("site", name) = a site. `little1` uses a site fixed to the palm at the rest position of `lfknuckle`
#: (see `LITTLE_MCP_REST_SITE`): Adroit's little metacarpal rotates with LFJ4, whereas the hand-frame
#: estimate needs palm-rigid points.
KEYPOINT_ANALOGUES: tuple[tuple[str, str], ...] = (
    ("body", "palm"),
    ("body", "thbase"), ("body", "thhub"), ("body", "thdistal"), ("site", "S_thtip"),
    ("body", "ffknuckle"), ("body", "ffmiddle"), ("body", "ffdistal"), ("site", "S_fftip"),
    ("body", "mfknuckle"), ("body", "mfmiddle"), ("body", "mfdistal"), ("site", "S_mftip"),
    ("body", "rfknuckle"), ("body", "rfmiddle"), ("body", "rfdistal"), ("site", "S_rftip"),
    ("site", "KP_little1_rest"), ("body", "lfmiddle"), ("body", "lfdistal"), ("site", "S_lftip"),
)
#: Name of the palm-fixed site added at the rest position of `lfknuckle`.
LITTLE_MCP_REST_SITE: str = "KP_little1_rest"
#: Prefix of the sites added to the hand-only model at every keypoint analogue (KP_00 ... KP_20).
KEYPOINT_SITE_PREFIX: str = "KP_"

# Keypoint indices in the common order (derived from the names above, never typed twice).
KP_WRIST: int = MANO_KEYPOINT_NAMES.index("wrist")
KP_INDEX_MCP: int = MANO_KEYPOINT_NAMES.index("index1")
KP_MIDDLE_MCP: int = MANO_KEYPOINT_NAMES.index("middle1")
KP_LITTLE_MCP: int = MANO_KEYPOINT_NAMES.index("little1")
#: Tips (T, I, M, R, L) and the last joints before them (thumb IP, finger DIPs).
KP_TIPS: tuple[int, ...] = tuple(MANO_KEYPOINT_NAMES.index(f"{f}4") for f in ("thumb", "index", "middle", "ring", "little"))
KP_DISTALS: tuple[int, ...] = tuple(MANO_KEYPOINT_NAMES.index(f"{f}3") for f in ("thumb", "index", "middle", "ring", "little"))
#: The middle-finger chain used for the bone-length scale: wrist, MCP, PIP, DIP, tip.
KP_MIDDLE_CHAIN: tuple[int, ...] = (KP_WRIST,) + tuple(MANO_KEYPOINT_NAMES.index(f"middle{i}") for i in (1, 2, 3, 4))

#: Bodies/geoms of the relocate scene that are not part of the hand (stripped for the hand-only model).
NON_HAND_BODIES: tuple[str, ...] = ("Object", "table", "vive_tracker")
NON_HAND_GEOMS: tuple[str, ...] = ("ground",)
NON_HAND_SITES: tuple[str, ...] = ("target",)
