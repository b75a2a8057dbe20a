#!/usr/bin/env bash
# Continues (or starts) this folder's joint run (configs/train/joint-ssp-uncertainty-hard-cpu.toml); see
# scripts/train-joint.sh. From the project root: bash models/ssp-uncertainty-hard/run.sh [SSP_BINARY] [THREADS]
exec bash scripts/train-joint.sh ssp-uncertainty-hard "$@"
