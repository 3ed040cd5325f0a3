"""A lerobot policy plugin: ACT with a per-sample loss, for `lerobot-train` with weights.

lerobot 0.4.4's `lerobot-train --use_rabc=true` calls `policy.forward(batch, reduction="none")`,
which only pi0, pi05 and smolvla accept; ACT's `forward(batch)` fails at the first step. This
package registers the policy type `act_weighted`: lerobot's ACT unchanged (model, processors,
checkpoint layout), whose `forward` also takes `reduction` and, with `sample_weights_path`,
weights each frame's loss by a `vf weights` sidecar. lerobot loads it from its own command line:

    lerobot-train --policy.discover_packages_path=features.lerobot_policy \
        --policy.type=act_weighted ...

(lerobot's `load_plugin` imports this package and each of its modules; the names follow
lerobot's convention for third-party policies: `configuration_X.py` holds `XConfig`,
`modeling_X.py` holds `XPolicy`.) Importing this package registers the type, as a program that
loads an `act_weighted` checkpoint must first. docs/weights.md shows both routes.
"""

from features.lerobot_policy.configuration_act_weighted import POLICY_TYPE, ACTWeightedConfig
from features.lerobot_policy.modeling_act_weighted import ACTWeightedPolicy

__all__ = ["POLICY_TYPE", "ACTWeightedConfig", "ACTWeightedPolicy"]
