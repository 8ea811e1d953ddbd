"""Export to and import from other tools' formats (ManiSkill3, HDF5, LeRobot): docs/interop.md."""
