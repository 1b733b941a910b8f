"""The napari dock widgets: thin layers over the core (one module per stage)."""

from ._docking import AllStagesWidget
from .analyze import AnalyzeWidget
from .fit import FitWidget
from .network import NetworkWidget
from .reconstruct import ReconstructWidget
from .views import ViewsWidget

__all__ = ["AllStagesWidget", "AnalyzeWidget", "FitWidget", "NetworkWidget", "ReconstructWidget",
           "ViewsWidget"]
