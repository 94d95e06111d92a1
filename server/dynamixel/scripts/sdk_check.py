#!/usr/bin/env python3
"""Drives a Dynamixel bus with ROBOTIS's official DynamixelSDK (Protocol 2.0) and prints
what it saw as one JSON object on stdout.

Used by server/dynamixel/tests/sdk.rs against the emulator, to check that the emulator
speaks the protocol as the vendor's own implementation does. Steps: ping every id, enable
torque, sync write goal positions (addr 116), wait, sync read present positions (addr 132),
broadcast ping, bulk read (model number of the first id, present position of the second).

usage: sdk_check.py PORT BAUD ID1,ID2,... GOAL1,GOAL2,...  (goals in ticks)
"""
import json
import sys
import time

from dynamixel_sdk import (COMM_SUCCESS, GroupBulkRead, GroupSyncRead, GroupSyncWrite,
                           PacketHandler, PortHandler, DXL_LOBYTE, DXL_HIBYTE, DXL_LOWORD,
                           DXL_HIWORD)

ADDR_MODEL_NUMBER = 0
ADDR_TORQUE_ENABLE = 64
ADDR_GOAL_POSITION = 116
ADDR_PRESENT_POSITION = 132


def main():
    port_name, baud = sys.argv[1], int(sys.argv[2])
    ids = [int(i) for i in sys.argv[3].split(",")]
    goals = [int(g) for g in sys.argv[4].split(",")]
    port = PortHandler(port_name)
    packets = PacketHandler(2.0)
    if not port.openPort() or not port.setBaudRate(baud):
        print(json.dumps({"error": f"cannot open {port_name} at {baud}"}))
        return 1
    report = {"models": {}, "ping_failures": {}, "torque_failures": {}, "positions": {}}
    for dxl_id in ids:
        model, result, error = packets.ping(port, dxl_id)
        if result == COMM_SUCCESS and error == 0:
            report["models"][str(dxl_id)] = model
        else:
            report["ping_failures"][str(dxl_id)] = packets.getTxRxResult(result)
    for dxl_id in ids:
        result, error = packets.write1ByteTxRx(port, dxl_id, ADDR_TORQUE_ENABLE, 1)
        if result != COMM_SUCCESS or error != 0:
            report["torque_failures"][str(dxl_id)] = packets.getTxRxResult(result)
    writer = GroupSyncWrite(port, packets, ADDR_GOAL_POSITION, 4)
    for dxl_id, goal in zip(ids, goals):
        writer.addParam(dxl_id, [DXL_LOBYTE(DXL_LOWORD(goal)), DXL_HIBYTE(DXL_LOWORD(goal)),
                                 DXL_LOBYTE(DXL_HIWORD(goal)), DXL_HIBYTE(DXL_HIWORD(goal))])
    report["sync_write"] = packets.getTxRxResult(writer.txPacket())
    time.sleep(0.5)
    reader = GroupSyncRead(port, packets, ADDR_PRESENT_POSITION, 4)
    for dxl_id in ids:
        reader.addParam(dxl_id)
    result = reader.txRxPacket()
    report["sync_read"] = packets.getTxRxResult(result)
    for dxl_id in ids:
        if reader.isAvailable(dxl_id, ADDR_PRESENT_POSITION, 4):
            value = reader.getData(dxl_id, ADDR_PRESENT_POSITION, 4)
            report["positions"][str(dxl_id)] = value - (1 << 32) if value >= 1 << 31 else value
    found, result = packets.broadcastPing(port)
    report["broadcast_ping"] = packets.getTxRxResult(result)
    report["broadcast_ids"] = sorted(found.keys())
    bulk = GroupBulkRead(port, packets)
    bulk.addParam(ids[0], ADDR_MODEL_NUMBER, 2)
    bulk.addParam(ids[1], ADDR_PRESENT_POSITION, 4)
    report["bulk_read"] = packets.getTxRxResult(bulk.txRxPacket())
    report["bulk"] = {
        "model": bulk.getData(ids[0], ADDR_MODEL_NUMBER, 2),
        "position": bulk.getData(ids[1], ADDR_PRESENT_POSITION, 4),
    }
    port.closePort()
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
