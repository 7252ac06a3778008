"""The discovery service: enumerate the CAN chain over LSS and publish its sequence."""
