"""The FDP policy (``--policy.type=fdp``).

- ``configuration_fdp``: ``FDPConfig``, registered with LeRobot on import;
- ``modeling_fdp``: ``FDPPolicy``, the ``PreTrainedPolicy`` (training losses, sampling, EMA);
- ``processor_fdp``: LeRobot's pre/post-processor pipelines;
- ``priority``: modality priority strings (``prop>vision``) resolved to feature keys;
- ``base_checkpoint``: the residual phase over a base checkpoint (resolve, adopt, check, load, pin);
- ``validation``: held-out validation loss and the choice of the base checkpoint by it;
- ``model_card``: the card pushed to a model hub.

Only the config is imported here, so registering the plugin stays light.
"""

from lerobot_fdp.policy.configuration_fdp import FDPConfig

__all__ = ["FDPConfig"]
