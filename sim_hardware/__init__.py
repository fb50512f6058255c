"""pdlor.sim_hardware"""
