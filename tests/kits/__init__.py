"""Test kits: offline stand-ins (plants, targets) that the tests and tools/ share; never imported by the programs."""
