// GENERATED from server/lidar_ips/protocol.py by tests/vectors/make_node_frames.py.
// Do not edit: regenerate with `.venv/bin/python tests/vectors/make_node_frames.py`;
// tests/test_protocol.py fails when this file and the Python constants drift.
// The protocol is described in docs/protocol.md. All fields are little-endian.
#pragma once

#include <stddef.h>
#include <stdint.h>

namespace x2node {
namespace protocol {

constexpr uint8_t kMagic0 = 0x4C;  // 'L'
constexpr uint8_t kMagic1 = 0x49;  // 'I'
constexpr uint8_t kVersionMajor = 1;
constexpr uint8_t kVersionMinor = 1;

// Message types (the high bit is set on gateway -> node messages).
constexpr uint8_t kTypeData = 0x01;
constexpr uint8_t kTypeStatus = 0x02;
constexpr uint8_t kTypeHello = 0x03;
constexpr uint8_t kTypeDataCompact = 0x04;
constexpr uint8_t kTypeWelcome = 0x81;
constexpr uint8_t kTypeAck = 0x82;
constexpr uint8_t kTypeError = 0x83;

// DATA flags.
constexpr uint8_t kDataFlagResent = 0x01;
constexpr uint8_t kDataFlagCounters = 0x02;

// Sizes in bytes.
constexpr size_t kCommonHeaderBytes = 8;
constexpr size_t kDataHeaderBytes = 28;
constexpr size_t kStatusHeaderBytes = 80;
constexpr size_t kHelloHeaderBytes = 20;
constexpr size_t kDataCompactHeaderBytes = 20;
constexpr size_t kWelcomeHeaderBytes = 24;
constexpr size_t kAckHeaderBytes = 16;
constexpr size_t kErrorHeaderBytes = 16;
constexpr size_t kCompactCountersBytes = 4;
constexpr size_t kMaxFrameBytes = 8192;
constexpr size_t kDefaultMaxFrameBytes = 2048;
constexpr size_t kMinMaxFrameBytes = 118;
constexpr size_t kMaxPayloadBytes = 8164;
constexpr size_t kMaxErrorReasonBytes = 96;
constexpr size_t kFirmwareVersionBytes = 24;
constexpr size_t kX2PacketHeaderBytes = 10;
constexpr size_t kX2MinPacketBytes = 12;
constexpr size_t kX2MaxPacketBytes = 90;
constexpr size_t kDefaultRingBytes = 98304;

// Other numbers.
constexpr uint8_t kX2MaxLsn = 40u;
constexpr uint32_t kX2SampleRateHz = 3000u;
constexpr uint32_t kX2ByteUs = 87u;
constexpr int8_t kRssiUnknown = 127;
constexpr uint32_t kNoSeq = 4294967295u;
constexpr uint32_t kSeqMax = 4294967294u;
constexpr uint64_t kU48Max = 281474976710655u;
constexpr uint16_t kDefaultAckEveryFrames = 16u;
constexpr uint16_t kDefaultAckIntervalMs = 250u;
constexpr uint16_t kDefaultStatusIntervalS = 10u;
constexpr uint32_t kHelloTimeoutMs = 5000u;
constexpr uint32_t kWelcomeTimeoutMs = 5000u;
constexpr uint32_t kAckTimeoutMs = 5000u;
constexpr uint32_t kReconnectMinMs = 500u;
constexpr uint32_t kReconnectMaxMs = 30000u;
constexpr uint32_t kReconnectJitterPercent = 25u;
constexpr uint32_t kReconnectSlowMs = 300000u;
constexpr uint32_t kDefaultFlushAfterUs = 18000u;

// WebSocket close codes (docs/protocol.md, 'Close codes').
constexpr uint16_t kCloseNormal = 1000;
constexpr uint16_t kCloseGoingAway = 1001;
constexpr uint16_t kCloseMessageTooBig = 1009;
constexpr uint16_t kCloseInternalError = 1011;
constexpr uint16_t kCloseTryAgainLater = 1013;
constexpr uint16_t kCloseBadHello = 4400;
constexpr uint16_t kCloseUnauthorized = 4401;
constexpr uint16_t kCloseForbidden = 4403;
constexpr uint16_t kCloseUnknownNode = 4404;
constexpr uint16_t kCloseReplaced = 4409;
constexpr uint16_t kCloseVersionMismatch = 4426;
constexpr uint16_t kCloseRateLimited = 4429;

// ERROR message codes.
constexpr uint16_t kErrorBadMagic = 1;
constexpr uint16_t kErrorTruncated = 2;
constexpr uint16_t kErrorTooLarge = 3;
constexpr uint16_t kErrorBadVersion = 4;
constexpr uint16_t kErrorLengthMismatch = 5;
constexpr uint16_t kErrorBadField = 6;
constexpr uint16_t kErrorBadPayload = 7;
constexpr uint16_t kErrorOutOfSequence = 8;

// DATA field offsets.
namespace data {
constexpr size_t kMagic = 0;
constexpr size_t kMajor = 2;
constexpr size_t kMinor = 3;
constexpr size_t kType = 4;
constexpr size_t kFlags = 5;
constexpr size_t kHeaderLen = 6;
constexpr size_t kSeq = 8;
constexpr size_t kPayloadLen = 12;
constexpr size_t kPacketCount = 14;
constexpr size_t kNodeClockUs = 16;
constexpr size_t kDroppedPackets = 24;
constexpr size_t kUartErrors = 26;
}  // namespace data

// STATUS field offsets.
namespace status {
constexpr size_t kMagic = 0;
constexpr size_t kMajor = 2;
constexpr size_t kMinor = 3;
constexpr size_t kType = 4;
constexpr size_t kFlags = 5;
constexpr size_t kHeaderLen = 6;
constexpr size_t kNodeClockUs = 8;
constexpr size_t kUptimeS = 16;
constexpr size_t kFreeHeapBytes = 20;
constexpr size_t kMinFreeHeapBytes = 24;
constexpr size_t kUartOverruns = 28;
constexpr size_t kUartErrors = 32;
constexpr size_t kDroppedPackets = 36;
constexpr size_t kRingDroppedFrames = 40;
constexpr size_t kReconnects = 44;
constexpr size_t kRingFrames = 48;
constexpr size_t kScanFreqCentihz = 50;
constexpr size_t kMotorDutyPermille = 52;
constexpr size_t kRssiDbm = 54;
constexpr size_t kResetReason = 55;
constexpr size_t kFirmwareVersion = 56;
}  // namespace status

// HELLO field offsets.
namespace hello {
constexpr size_t kMagic = 0;
constexpr size_t kMajor = 2;
constexpr size_t kMinor = 3;
constexpr size_t kType = 4;
constexpr size_t kFlags = 5;
constexpr size_t kHeaderLen = 6;
constexpr size_t kBootId = 8;
constexpr size_t kOldestSeq = 12;
constexpr size_t kNextSeq = 16;
}  // namespace hello

// DATA_COMPACT field offsets.
namespace data_compact {
constexpr size_t kMagic = 0;
constexpr size_t kMajor = 2;
constexpr size_t kMinor = 3;
constexpr size_t kType = 4;
constexpr size_t kFlags = 5;
constexpr size_t kHeaderLen = 6;
constexpr size_t kSeq = 8;
constexpr size_t kPayloadLen = 12;
constexpr size_t kNodeClockLo = 14;
constexpr size_t kNodeClockHi = 18;
constexpr size_t kDroppedPackets = 20;
constexpr size_t kUartErrors = 22;
}  // namespace data_compact

// WELCOME field offsets.
namespace welcome {
constexpr size_t kMagic = 0;
constexpr size_t kMajor = 2;
constexpr size_t kMinor = 3;
constexpr size_t kType = 4;
constexpr size_t kFlags = 5;
constexpr size_t kHeaderLen = 6;
constexpr size_t kBootId = 8;
constexpr size_t kResumeSeq = 12;
constexpr size_t kMaxFrameBytes = 16;
constexpr size_t kAckEveryFrames = 18;
constexpr size_t kAckIntervalMs = 20;
constexpr size_t kStatusIntervalS = 22;
}  // namespace welcome

// ACK field offsets.
namespace ack {
constexpr size_t kMagic = 0;
constexpr size_t kMajor = 2;
constexpr size_t kMinor = 3;
constexpr size_t kType = 4;
constexpr size_t kFlags = 5;
constexpr size_t kHeaderLen = 6;
constexpr size_t kBootId = 8;
constexpr size_t kNextSeq = 12;
}  // namespace ack

// ERROR field offsets.
namespace error {
constexpr size_t kMagic = 0;
constexpr size_t kMajor = 2;
constexpr size_t kMinor = 3;
constexpr size_t kType = 4;
constexpr size_t kFlags = 5;
constexpr size_t kHeaderLen = 6;
constexpr size_t kCode = 8;
constexpr size_t kReasonLen = 10;
constexpr size_t kSeq = 12;
}  // namespace error

}  // namespace protocol
}  // namespace x2node
