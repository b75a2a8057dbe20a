#!/usr/bin/env bash
# Continues (or starts) this folder's joint run (configs/train/joint-sp-uniform-cpu.toml); see
# scripts/train-joint.sh. From the project root: bash models/sp-uniform/run.sh [SSP_BINARY] [THREADS]
exec bash scripts/train-joint.sh sp-uniform "$@"
