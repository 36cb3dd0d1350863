"""icwm.client"""
