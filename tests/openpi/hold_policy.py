"""The numpy twin of ``tests/fixtures/policies/valid.onnx``, with openpi's ``infer`` interface.

It holds the joints it is given, nudging the last one by 0.01 × the image's mean brightness,
for a chunk of 8 actions (7 joint targets + the gripper, closed). ``policy_server.py`` serves
it over openpi's protocol; ``portal-client serve-policy --policy hold_policy.py:HoldPolicy``
serves it through the portal's agent. Needs only numpy.
"""

import numpy as np


class HoldPolicy:
    """image [64, 64, 3] uint8 + joints [7] -> actions [8, 8]."""

    def infer(self, obs: dict) -> dict:
        joints = np.asarray(obs["observation/joint_position"], dtype=np.float32)
        image = np.asarray(obs["observation/image"], dtype=np.float32) / np.float32(255.0)
        mean = image.mean(dtype=np.float32)
        step = np.zeros(8, dtype=np.float32)
        step[:7] = joints
        step[6] = joints[6] + np.float32(0.01) * mean
        return {"actions": np.tile(step, (8, 1))}
