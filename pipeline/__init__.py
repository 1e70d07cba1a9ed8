"""hhpe.pipeline"""
