#!/usr/bin/env bash
# Continues (or starts) this folder's joint run (configs/train/joint-ssp-central-tensioner-240x320-cpu.toml); see
# scripts/train-joint.sh. From the project root: bash models/ssp-central-tensioner-240x320/run.sh [SSP_BINARY] [THREADS]
exec bash scripts/train-joint.sh ssp-central-tensioner-240x320 "$@"
