// The ring, and the uplink's ack/resend logic under simulated disconnects.
#include <doctest/doctest.h>
#include <string.h>

#include <deque>
#include <map>
#include <vector>

#include "test_util.h"
#include "x2node/link.h"
#include "x2node/uplink.h"
#include "x2node/wire.h"

using namespace x2node;
namespace p = x2node::protocol;

static std::vector<uint8_t> data_frame(uint32_t seq, size_t payload, bool compact = false) {
  DataHeader h{};
  h.seq = seq;
  h.payload_len = static_cast<uint16_t>(payload);
  h.packet_count = 1;
  h.uart_errors = static_cast<uint16_t>(seq % 3 == 0);  // some compact ones with counters
  const size_t head = compact ? compact_header_bytes(h) : 28;
  std::vector<uint8_t> f(head + payload, static_cast<uint8_t>(seq));
  if (compact) {
    encode_compact_data_header(f.data(), h);
  } else {
    encode_data_header(f.data(), h);
  }
  return f;
}

TEST_CASE("the ring keeps the newest frames within its size, whatever the wrap, like a deque") {
  Rng rng(99);
  const size_t ring_bytes = 3000, max_frame = 400;
  std::vector<uint8_t> store(FrameRing::storage_bytes(ring_bytes, max_frame));
  FrameRing ring(store.data(), store.size(), ring_bytes);
  std::deque<std::vector<uint8_t>> model;
  size_t model_bytes = 0;
  uint32_t model_dropped = 0, seq = 0;
  for (int step = 0; step < 20000; ++step) {
    const uint32_t r = rng.below(10);
    if (r < 7) {
      auto f = data_frame(seq++, 12 + rng.below(max_frame - 40));
      model.push_back(f);
      model_bytes += f.size();
      while (model_bytes > ring_bytes) {
        model_bytes -= model.front().size();
        model.pop_front();
        ++model_dropped;
      }
      CHECK(ring.push(f.data(), f.size()));
    } else if (r < 9 && !model.empty()) {
      const uint32_t below = get_u32(model.front().data() + 8) + rng.below(4);
      while (!model.empty() && get_u32(model.front().data() + 8) < below) {
        model_bytes -= model.front().size();
        model.pop_front();
      }
      ring.free_below(below);
    }
    REQUIRE(ring.frames() == model.size());
    REQUIRE(ring.bytes() == model_bytes);
    REQUIRE(ring.dropped_frames() == model_dropped);
    size_t i = 0;
    for (size_t pos = ring.first(); pos != FrameRing::kEnd; pos = ring.next(pos), ++i) {
      REQUIRE(i < model.size());
      REQUIRE(ring.frame_len(pos) == model[i].size());
      REQUIRE(memcmp(ring.frame(pos), model[i].data(), model[i].size()) == 0);
    }
    REQUIRE(i == model.size());
  }
}

TEST_CASE("frames longer than a WELCOME's limit are dropped from the middle of the ring") {
  std::vector<uint8_t> store(FrameRing::storage_bytes(4000, 600));
  FrameRing ring(store.data(), store.size(), 4000);
  for (uint32_t s = 0; s < 6; ++s) {
    auto f = data_frame(s, s % 2 ? 500 : 50);
    ring.push(f.data(), f.size());
  }
  ring.drop_longer_than(200);
  CHECK(ring.frames() == 3);
  CHECK(ring.dropped_frames() == 3);
  std::vector<uint32_t> seqs;
  for (size_t pos = ring.first(); pos != FrameRing::kEnd; pos = ring.next(pos)) seqs.push_back(ring.seq(pos));
  CHECK(seqs == std::vector<uint32_t>{0, 2, 4});
  ring.free_below(3);
  CHECK(ring.oldest_seq() == 4);
}

TEST_CASE("DATA_COMPACT frames are kept beside DATA ones and dropped for a 1.0 gateway") {
  std::vector<uint8_t> store(FrameRing::storage_bytes(4000, 600));
  FrameRing ring(store.data(), store.size(), 4000);
  std::vector<std::vector<uint8_t>> made;
  for (uint32_t s = 0; s < 7; ++s) {
    made.push_back(data_frame(s, 40 + 30 * s, s % 2 == 1));
    ring.push(made.back().data(), made.back().size());
  }
  size_t i = 0;
  for (size_t pos = ring.first(); pos != FrameRing::kEnd; pos = ring.next(pos), ++i) {
    REQUIRE(ring.frame_len(pos) == made[i].size());  // 20, 24 or 28 header bytes
    CHECK(memcmp(ring.frame(pos), made[i].data(), made[i].size()) == 0);
  }
  ring.drop_type(p::kTypeDataCompact);
  CHECK(ring.frames() == 4);
  CHECK(ring.dropped_frames() == 3);
  std::vector<uint32_t> seqs;
  for (size_t pos = ring.first(); pos != FrameRing::kEnd; pos = ring.next(pos)) seqs.push_back(ring.seq(pos));
  CHECK(seqs == std::vector<uint32_t>{0, 2, 4, 6});
}

// A gateway that behaves as docs/protocol.md says: in-order delivery, gaps, duplicates,
// cumulative ACKs every 16 frames. `minor`: what its WELCOME says (1: DATA_COMPACT welcome).
struct FakeGateway {
  uint8_t minor = 1;
  uint32_t compact_frames = 0;
  uint32_t boot_id = 0, next_seq = 0;
  std::vector<uint32_t> delivered;
  std::vector<uint8_t> payload;  // delivered packets, in order
  uint32_t gaps = 0, duplicates = 0, unacked = 0;
  std::vector<std::vector<uint8_t>> to_node;

  void receive(const std::vector<uint8_t>& m) {
    REQUIRE(m.size() >= 8);
    if (m[4] == p::kTypeHello) {
      const uint32_t boot = get_u32(m.data() + 8), oldest = get_u32(m.data() + 12);
      if (boot != boot_id) {
        boot_id = boot;
        next_seq = oldest;
      } else if (oldest > next_seq) {
        ++gaps;
        next_seq = oldest;
      }
      std::vector<uint8_t> w(24, 0);
      const uint8_t head[8] = {0x4C, 0x49, 1, minor, p::kTypeWelcome, 0, 24, 0};
      memcpy(w.data(), head, 8);
      put_u32(w.data() + 8, boot_id);
      put_u32(w.data() + 12, next_seq);
      put_u16(w.data() + 16, 2048);
      put_u16(w.data() + 18, 16);
      put_u16(w.data() + 20, 250);
      put_u16(w.data() + 22, 10);
      to_node.push_back(w);
    } else if (m[4] == p::kTypeData || m[4] == p::kTypeDataCompact) {
      if (m[4] == p::kTypeDataCompact) {
        REQUIRE(minor >= 1);  // never to a gateway that cannot read it
        ++compact_frames;
      }
      const uint32_t seq = get_u32(m.data() + 8);
      const size_t header_len = get_u16(m.data() + 6);
      if (seq < next_seq) {
        ++duplicates;
      } else {
        if (seq > next_seq) ++gaps;
        delivered.push_back(seq);
        payload.insert(payload.end(), m.begin() + static_cast<std::ptrdiff_t>(header_len), m.end());
        next_seq = seq + 1;
      }
      if (++unacked >= 16) ack();
    }
  }
  void ack() {
    unacked = 0;
    std::vector<uint8_t> a(16, 0);
    const uint8_t head[8] = {0x4C, 0x49, 1, 0, p::kTypeAck, 0, 16, 0};
    memcpy(a.data(), head, 8);
    put_u32(a.data() + 8, boot_id);
    put_u32(a.data() + 12, next_seq);
    to_node.push_back(a);
  }
};

TEST_CASE("under random disconnects every frame is delivered once, in order, none lost") {
  Rng rng(4242);
  static UplinkStorage<> store;
  UplinkConfig cfg;
  Uplink up(0xC0FFEE01u, cfg, store.buffers());
  Link link(up, 7);
  FakeGateway gw;
  Wire wire;
  std::vector<uint8_t> stream = random_x2_stream(rng, 4000);
  std::vector<uint8_t> sent_packets;
  Collect reference;
  {
    Framer f;
    f.feed(stream.data(), stream.size(), reference);
    for (auto& pk : reference.packets) sent_packets.insert(sent_packets.end(), pk.bytes.begin(), pk.bytes.end());
  }
  uint64_t now = 1000000;
  size_t at = 0;
  bool up_link = false;
  int disconnects = 0;
  Status platform{};
  while (at < stream.size() || !up.ring().empty() || up.framer().packets != up.counters().packets) {
    REQUIRE(now < 4000000000ull);
    if (at < stream.size()) {
      const size_t n = std::min<size_t>(stream.size() - at, 1 + rng.below(200));
      up.feed_received(stream.data() + at, n, now, wire);
      at += n;
    } else {
      up.flush(wire);
    }
    switch (link.tick(now, wire, platform)) {
      case Link::Action::kConnect:
        if (rng.below(3) == 0) {
          link.ended(LinkEnd::kConnectFailed, 0, now);
        } else {
          link.opened(now, wire);
          up_link = true;
        }
        break;
      case Link::Action::kDrop:
        link.ended(LinkEnd::kDropped, 0, now);
        up_link = false;
        break;
      case Link::Action::kNone:
        break;
    }
    // The wire: a disconnect loses what is in flight both ways.
    if (up_link && rng.below(60) == 0) {
      const size_t keep = wire.sent.empty() ? 0 : rng.below(static_cast<uint32_t>(wire.sent.size()));
      for (size_t i = 0; i < keep; ++i) gw.receive(wire.sent[i]);
      wire.sent.clear();
      gw.to_node.clear();
      link.ended(LinkEnd::kClosed, 1006, now);
      up_link = false;
      ++disconnects;
    }
    if (up_link) {
      for (auto& m : wire.sent) gw.receive(m);
      if (rng.below(4) == 0) gw.ack();
      auto replies = gw.to_node;
      gw.to_node.clear();
      wire.sent.clear();
      for (auto& r : replies) link.message(r.data(), r.size(), now, wire);
    } else {
      wire.sent.clear();
    }
    now += 5000 + rng.below(20000);
  }
  CHECK(disconnects > 10);
  CHECK(gw.compact_frames > up.counters().frames / 2);  // all but those made before a WELCOME
  CHECK(up.counters().frames_resent > 0);
  CHECK(up.ring().dropped_frames() == 0);
  CHECK(gw.gaps == 0);
  REQUIRE(gw.delivered.size() == up.counters().frames);
  for (size_t i = 0; i < gw.delivered.size(); ++i) CHECK(gw.delivered[i] == i);
  CHECK(gw.payload == sent_packets);
}

TEST_CASE("a full ring drops its oldest frames and the gateway sees one gap") {
  static UplinkStorage<4096, 2048> store;
  UplinkConfig cfg;
  cfg.ring_bytes = 4096;
  Uplink up(5, cfg, store.buffers());
  Wire wire;
  auto pk = make_packet(0, 40, 100);  // 90 bytes
  uint64_t now = 0;
  for (int i = 0; i < 200; ++i) {
    up.feed_received(pk.data(), pk.size(), now, wire);
    now += 16000;  // each packet closes the previous one's frame
  }
  up.flush(wire);
  CHECK(wire.sent.empty());  // offline: nothing goes out
  CHECK(up.ring().bytes() <= 4096);
  CHECK(up.ring().dropped_frames() == up.counters().frames - up.ring().frames());
  FakeGateway gw;
  uint8_t hello[20];
  gw.receive(std::vector<uint8_t>(hello, hello + up.connect(hello)));
  up.on_message(gw.to_node[0].data(), gw.to_node[0].size(), now, wire);
  CHECK(wire.sent.size() == up.ring().frames());
  for (auto& m : wire.sent) gw.receive(m);
  CHECK(gw.delivered.front() == up.oldest_seq());
  CHECK(gw.delivered.back() == up.next_seq() - 1);
}

TEST_CASE("frames are stamped by the clock rule and closed after flush_after_us") {
  static UplinkStorage<> store;
  Uplink up(9, UplinkConfig(), store.buffers());
  Wire wire;
  auto a = make_packet(0, 8, 100);  // 26 bytes
  auto ring = make_packet(0x79, 1, 0);
  std::vector<uint8_t> chunk = ring;
  chunk.insert(chunk.end(), a.begin(), a.end());
  up.feed_received(chunk.data(), chunk.size(), 2000000, wire);
  uint64_t due = 0;
  REQUIRE(up.flush_due(due));
  CHECK(due == 2000000 + p::kDefaultFlushAfterUs);
  up.poll(due - 1, wire);
  CHECK(up.ring().frames() == 0);
  up.poll(due, wire);
  REQUIRE(up.ring().frames() == 1);
  const uint8_t* f = up.ring().frame(up.ring().first());
  // ring start: 38 bytes back, no samples
  CHECK(get_u64(f + 16) == 2000000 - 38 * 87);
  CHECK(get_u16(f + 14) == 2);
}

TEST_CASE("a 1.0 gateway gets DATA frames; the ring's DATA_COMPACT ones are dropped, counted") {
  static UplinkStorage<8192, 2048> store;
  Uplink up(9, UplinkConfig(), store.buffers());
  Wire wire;
  auto pk = make_packet(0, 40, 100);
  uint64_t now = 0;
  FakeGateway gw;  // minor 1 first
  uint8_t hello[20];
  gw.receive(std::vector<uint8_t>(hello, hello + up.connect(hello)));
  up.on_message(gw.to_node[0].data(), gw.to_node[0].size(), now, wire);
  CHECK(up.compact());
  for (int i = 0; i < 3; ++i, now += 30000) {
    up.feed_received(pk.data(), pk.size(), now, wire);
    up.poll(now + p::kDefaultFlushAfterUs, wire);  // one packet a frame
  }
  REQUIRE(wire.sent.size() == 3);
  for (auto& m : wire.sent) CHECK((m[4] == p::kTypeDataCompact && m.size() == 20 + pk.size()));
  wire.sent.clear();
  // Reconnect to a 1.0 gateway: the 3 unacknowledged compact frames cannot go to it.
  FakeGateway old;
  old.minor = 0;
  old.receive(std::vector<uint8_t>(hello, hello + up.connect(hello)));
  up.on_message(old.to_node[0].data(), old.to_node[0].size(), now, wire);
  CHECK(!up.compact());
  CHECK(wire.sent.empty());
  CHECK(up.ring().dropped_frames() == 3);
  up.feed_received(pk.data(), pk.size(), now, wire);
  up.flush(wire);
  REQUIRE(wire.sent.size() == 1);
  CHECK((wire.sent[0][4] == p::kTypeData && wire.sent[0].size() == 28 + pk.size()));
  old.receive(wire.sent[0]);
  CHECK(old.delivered.size() == 1);
}
