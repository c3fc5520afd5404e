"""Plants the loop can drive besides a model's own Python plant: the FMI instance, the FMU
plant adapter and the checked FMU archive."""
