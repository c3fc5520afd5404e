"""Many runs: sweeps on Dask, the capacity study, the robustness matrix and their figures."""
