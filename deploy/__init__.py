"""Zenoh configs, systemd units and the network-namespace script of a deployment (package data)."""
