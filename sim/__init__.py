"""swarmguard.sim: batched MPE-style multi-UAV scenarios, Byzantine attacks and the SITL vehicle simulator."""
