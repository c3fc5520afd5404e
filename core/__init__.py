"""The contract every floor shares: the loop's data types and protocols, the settings schema,
the error base, the plant and FMU-export descriptions, units, the compiled-code cache and
native calls. No physics, no market."""
