"""ProWAM as a LeRobot policy plugin (``--policy.type=prowam``).

LeRobot finds it through ``--policy.discover_packages_path=lerobot_policy_prowam`` (its parser
imports the package, whose import registers the ``prowam`` config), then resolves
``modeling_prowam.ProWAMPolicy`` and ``processor_prowam.make_prowam_pre_post_processors`` by
its naming convention.
"""

from lerobot_policy_prowam.configuration_prowam import ProWAMConfig
from lerobot_policy_prowam.modeling_prowam import ProWAMPolicy
from lerobot_policy_prowam.processor_prowam import make_prowam_pre_post_processors

__all__ = ["ProWAMConfig", "ProWAMPolicy", "make_prowam_pre_post_processors"]
