"""fwuav-drake: the Monarch flapping-wing MAV of Tejaswi & Lee, on Drake."""
from .kinematics import DEVIATION_CHANNELS, WingKinematics
from .model import ABDOMEN_MODES, FlappingWingModel
from .morphology import VARIANTS, Morphology, monarch_morphology

__version__ = "0.1.0"

__all__ = [
    "ABDOMEN_MODES",
    "DEVIATION_CHANNELS",
    "FlappingWingModel",
    "Morphology",
    "VARIANTS",
    "WingKinematics",
    "monarch_morphology",
    "__version__",
]
