"""The paper's two-site benchmark: the one symbolic model (:mod:`.equations`), its parameters,
equilibria, instruments, Python plant, FMU export and safety; ``PLANT`` describes it to the rest of
the project (:class:`districtfr.core.plant.PlantModel`)."""
from .plant import PLANT

__all__ = ["PLANT"]
