"""Shared by pacl's Python bridges (`bridges/franka`, `bridges/robosuite`): the robot
protocol's generated stubs (`protocol`), its server side with pacl's semantics (`server`) and a
small blocking client (`client`)."""
