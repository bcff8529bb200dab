// x2node-host: the firmware core on a POSIX machine, as the ESP32 runs it. Reads X2 bytes
// from a serial port / pty (stamped on each read by the clock rule) or a capture file
// (.x2t: its own record times; raw .bin: counted at 3000 samples/s) and streams them to a
// gateway over a real WebSocket: HELLO/WELCOME, resend from the ring, ACKs, STATUS, and the
// firmware's reconnect policy (back-off with jitter; refusals back off 5 min).
//
//   x2node-host --gateway ws://HOST:PORT --node ID --token T
//               (--serial PORT | --file CAPTURE.x2t|.bin [--realtime]) [--seconds N]
//
// Exit status: 0 every frame acknowledged at the end of a file, 1 some were not, 2 usage.
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "ws_client.h"
#include "x2node/link.h"
#include "x2node/uplink.h"
#include "x2node/wire.h"

namespace {

uint64_t clock_us() {
  timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return static_cast<uint64_t>(ts.tv_sec) * 1000000u + static_cast<uint64_t>(ts.tv_nsec) / 1000u;
}

volatile sig_atomic_t g_stop = 0;
void on_signal(int) { g_stop = 1; }

x2node::UplinkStorage<> g_storage;

struct Sink final : x2node::MessageSink {
  WsClient* ws = nullptr;
  uint64_t bytes = 0;
  bool broken = false;
  void send(const uint8_t* d, size_t n) override {
    if (!ws->is_open() || broken) return;  // DATA stays in the ring; resent after WELCOME
    if (!ws->send_binary(d, n)) {
      broken = true;
      return;
    }
    bytes += n;
  }
};

struct Source {
  int fd = -1;
  bool serial = false;
  bool x2t = false;
  bool realtime = false;
  bool done = false;
  // .x2t record being fed
  uint8_t rec[65536 + 10];
  size_t rec_len = 0;
  uint64_t rec_t = 0;
  bool have_rec = false;
  bool first = true;
  uint64_t t0 = 0;
  uint64_t raw_bytes = 0;

  bool read_exact(uint8_t* p, size_t n) {
    size_t got = 0;
    while (got < n) {
      const ssize_t r = read(fd, p + got, n - got);
      if (r < 0 && errno == EINTR) continue;
      if (r <= 0) return false;
      got += static_cast<size_t>(r);
    }
    return true;
  }
  // Loads the next record (a raw file is cut in 512-byte records with no time).
  bool load() {
    if (x2t) {
      uint8_t head[10];
      if (!read_exact(head, 10)) return false;
      rec_t = x2node::get_u64(head);
      rec_len = x2node::get_u16(head + 8);
      return read_exact(rec, rec_len);
    }
    const ssize_t r = read(fd, rec, 512);
    if (r <= 0) return false;
    rec_len = static_cast<size_t>(r);
    // A raw dump is paced by counting samples: ~2 bytes per sample at 3000 Hz.
    rec_t = raw_bytes * 1000000u / 6000u;
    raw_bytes += rec_len;
    return true;
  }
};

bool open_serial(const char* path, int& fd) {
  fd = open(path, O_RDONLY | O_NOCTTY | O_NONBLOCK | O_CLOEXEC);
  if (fd < 0) return false;
  termios t{};
  if (tcgetattr(fd, &t) == 0) {  // a pty or a real port: raw 115200 8N1
    cfmakeraw(&t);
    cfsetispeed(&t, B115200);
    cfsetospeed(&t, B115200);
    t.c_cflag |= CLOCAL | CREAD;
    tcsetattr(fd, TCSANOW, &t);
  }
  return true;
}

void usage() {
  fprintf(stderr,
          "usage: x2node-host --gateway ws://HOST:PORT --node ID --token T\n"
          "                   (--serial PORT | --file CAPTURE.x2t|.bin [--realtime])"
          " [--seconds N] [--final-ack-timeout S]\n");
}

void url_path(const char* node, char* out, size_t cap) {
  int n = snprintf(out, cap, "/api/v1/nodes/");
  for (const char* c = node; *c && static_cast<size_t>(n) + 4 < cap; ++c) {
    const bool plain = (*c >= 'a' && *c <= 'z') || (*c >= 'A' && *c <= 'Z') ||
                       (*c >= '0' && *c <= '9') || *c == '-' || *c == '_' || *c == '.' ||
                       *c == '~';
    n += plain ? snprintf(out + n, cap - n, "%c", *c)
               : snprintf(out + n, cap - n, "%%%02X", static_cast<unsigned char>(*c));
  }
  snprintf(out + n, cap - n, "/stream");
}

}  // namespace

int main(int argc, char** argv) {
  const char* gateway = nullptr;
  const char* node = nullptr;
  const char* token = getenv("LIDAR_IPS_NODE_TOKEN");
  const char* serial = nullptr;
  const char* file = nullptr;
  bool realtime = false;
  double seconds = 0;
  double final_ack_s = 10;
  for (int i = 1; i < argc; ++i) {
    const char* a = argv[i];
    const char* v = i + 1 < argc ? argv[i + 1] : nullptr;
    if (!strcmp(a, "--realtime")) {
      realtime = true;
      continue;
    }
    if (!v) {
      usage();
      return 2;
    }
    if (!strcmp(a, "--gateway")) gateway = v;
    else if (!strcmp(a, "--node")) node = v;
    else if (!strcmp(a, "--token")) token = v;
    else if (!strcmp(a, "--serial")) serial = v;
    else if (!strcmp(a, "--file")) file = v;
    else if (!strcmp(a, "--seconds")) seconds = atof(v);
    else if (!strcmp(a, "--final-ack-timeout")) final_ack_s = atof(v);
    else {
      usage();
      return 2;
    }
    ++i;
  }
  WsUrl url;
  if (!gateway || !node || !*node || !token || (!serial) == (!file) ||
      !ws_parse_url(gateway, url)) {
    usage();
    return 2;
  }
  char path[512];
  url_path(node, path, sizeof path);
  signal(SIGINT, on_signal);
  signal(SIGTERM, on_signal);
  signal(SIGPIPE, SIG_IGN);

  Source src;
  src.realtime = realtime;
  if (serial) {
    if (!open_serial(serial, src.fd)) {
      fprintf(stderr, "x2node-host: cannot open %s: %s\n", serial, strerror(errno));
      return 2;
    }
    src.serial = true;
  } else {
    src.fd = open(file, O_RDONLY | O_CLOEXEC);
    if (src.fd < 0) {
      fprintf(stderr, "x2node-host: cannot open %s: %s\n", file, strerror(errno));
      return 2;
    }
    const size_t n = strlen(file);
    src.x2t = n > 4 && !strcmp(file + n - 4, ".x2t");
  }

  const uint64_t start = clock_us();
  uint32_t seed = static_cast<uint32_t>(start ^ (static_cast<uint64_t>(getpid()) << 16));
  const uint32_t boot_id = (seed * 2654435761u) | 1u;
  x2node::UplinkConfig cfg;
  x2node::Uplink up(boot_id, cfg, g_storage.buffers());
  x2node::Link link(up, seed);
  WsClient ws;
  Sink sink;
  sink.ws = &ws;
  x2node::Status platform{};
  platform.firmware_version = "x2node-host 0.1";
  platform.motor_duty_permille = 0xFFFF;
  platform.rssi_dbm = 127;
  bool finished = false;
  uint64_t final_deadline = 0;
  uint64_t stop_at = seconds > 0 ? start + static_cast<uint64_t>(seconds * 1e6) : 0;

  while (!g_stop) {
    uint64_t now = clock_us();
    platform.uptime_s = static_cast<uint32_t>((now - start) / 1000000u);
    switch (link.tick(now, sink, platform)) {
      case x2node::Link::Action::kConnect: {
        int status = 0;
        const WsClient::Open r = ws.open(url, path, token, 10000, status);
        now = clock_us();
        if (r == WsClient::Open::kOk) {
          sink.broken = false;
          link.opened(now, sink);
          fprintf(stderr, "x2node-host: connected to %s%s\n", gateway, path);
        } else {
          link.ended(r == WsClient::Open::kHttpStatus ? x2node::LinkEnd::kHttpStatus
                                                      : x2node::LinkEnd::kConnectFailed,
                     static_cast<uint16_t>(status), now);
          fprintf(stderr, "x2node-host: cannot connect (%s %d): retrying in %u ms\n",
                  r == WsClient::Open::kHttpStatus ? "HTTP" : "error", status,
                  link.last_delay_ms());
        }
        break;
      }
      case x2node::Link::Action::kDrop:
        ws.abort();  // a close handshake would wait on the dead peer
        link.ended(x2node::LinkEnd::kDropped, 0, now);
        fprintf(stderr, "x2node-host: no WELCOME or ACK in time: link dropped, retrying in %u ms\n",
                link.last_delay_ms());
        break;
      case x2node::Link::Action::kNone:
        break;
    }
    if (sink.broken && link.connected()) {
      ws.abort();
      link.ended(x2node::LinkEnd::kClosed, 1006, now);
      fprintf(stderr, "x2node-host: connection lost: retrying in %u ms\n", link.last_delay_ms());
    }

    // The source. A file is read only while the ring has room (nothing dropped) unless
    // --realtime; a serial port is read whenever bytes are there (below).
    int wait_ms = static_cast<int>((link.next_deadline_us(now) - now) / 1000u);
    if (!src.serial && !src.done) {
      if (!src.have_rec) {
        if (src.load()) {
          src.have_rec = true;
          if (src.first) src.t0 = src.rec_t;
        } else {
          src.done = true;
        }
      }
      if (src.have_rec) {
        const uint64_t rel = src.rec_t - src.t0;
        const uint64_t due = start + rel;
        const bool room = up.ring().empty() ||
                          up.ring().bytes() + 2 * src.rec_len + up.max_frame_bytes() <= cfg.ring_bytes;
        if (stop_at && due > stop_at) {
          src.done = true;
        } else if (src.realtime ? now >= due : room) {
          // Capture times rebased to the node clock at the start.
          up.feed_samples(src.rec, src.rec_len, src.x2t || src.first, start + rel, now, sink);
          src.first = false;
          src.have_rec = false;
          wait_ms = 0;
        } else if (src.realtime) {
          const int w = static_cast<int>((due - now) / 1000u);
          if (w < wait_ms) wait_ms = w;
        }
      }
    }
    if (stop_at && now >= stop_at) src.done = true;
    if (src.done && !finished) {
      finished = true;
      up.flush(sink);
      final_deadline = clock_us() + static_cast<uint64_t>(final_ack_s * 1e6);
    }
    if (finished && up.ring().empty() && up.streaming()) break;
    if (finished && clock_us() >= final_deadline) break;

    pollfd fds[2];
    int nfds = 0;
    int ws_i = -1, src_i = -1;
    if (ws.is_open()) {
      ws_i = nfds;
      fds[nfds++] = pollfd{ws.fd(), POLLIN, 0};
    }
    if (src.serial && !src.done) {
      src_i = nfds;
      fds[nfds++] = pollfd{src.fd, POLLIN, 0};
    }
    if (wait_ms < 0) wait_ms = 0;
    if (finished && wait_ms > 50) wait_ms = 50;
    const int r = poll(fds, static_cast<nfds_t>(nfds), wait_ms);
    if (r < 0 && errno != EINTR) break;
    now = clock_us();
    if (src_i >= 0 && (fds[src_i].revents & (POLLIN | POLLHUP | POLLERR))) {
      uint8_t buf[4096];
      const ssize_t n = read(src.fd, buf, sizeof buf);
      if (n > 0) {
        up.feed_received(buf, static_cast<size_t>(n), now, sink);  // stamp on the read
      } else if (n == 0 || (errno != EAGAIN && errno != EINTR)) {
        src.done = true;
      }
    }
    if (ws_i >= 0 && (fds[ws_i].revents & (POLLIN | POLLHUP | POLLERR))) {
      uint16_t code = 0;
      const bool open = ws.read_available(
          [&](const uint8_t* d, size_t n) {
            const bool was = up.streaming();
            link.message(d, n, clock_us(), sink);
            if (!was && up.streaming()) {
              fprintf(stderr, "x2node-host: welcomed, resuming at seq %u\n",
                      up.welcome().seq);
            }
          },
          code);
      if (!open) {
        link.ended(x2node::LinkEnd::kClosed, code, clock_us());
        fprintf(stderr, "x2node-host: connection closed (%u): retrying in %u ms\n", code,
                link.last_delay_ms());
      }
    }
  }
  if (ws.is_open()) {
    ws.send_close(1000);
    ws.abort();
  }
  const auto& c = up.counters();
  const uint32_t unacked = static_cast<uint32_t>(up.ring().frames()) + up.ring().dropped_frames();
  printf("%u frames (%u packets), %llu bytes sent, %u resent, %u reconnects, %u acks: %s\n",
         c.frames, c.packets, static_cast<unsigned long long>(sink.bytes), c.frames_resent,
         c.connections > 0 ? c.connections - 1 : 0, c.acks,
         unacked == 0 ? "all acknowledged" : "NOT all acknowledged");
  return unacked == 0 ? 0 : 1;
}
