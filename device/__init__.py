"""hhpe.device"""
