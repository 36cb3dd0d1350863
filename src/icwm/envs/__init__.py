"""icwm.envs"""
