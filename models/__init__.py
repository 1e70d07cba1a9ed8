"""hhpe.models"""
