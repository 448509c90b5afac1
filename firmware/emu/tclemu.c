/* tclemu — run the Uno firmware in simavr with its UART on a TCP port and a log of pin changes
 * stamped with *simulated* time (plus an optional VCD for GTKWave).
 *
 *   tclemu -f firmware.elf [-p PORT] [-l pins.log] [-v trace.vcd] [-t SECONDS] [-r]
 *
 *   -p PORT  TCP port of the UART (0 = any free port; the port is printed as "PORT <n>" on stdout)
 *            open it with pyserial: serial_for_url("socket://127.0.0.1:<n>")
 *   -l FILE  pin log: one line per change of PB0..PB5 (D8..D13): "<cycle> <ns> D<pin> <0|1>"
 *   -v FILE  VCD trace of the same pins
 *   -t SEC   stop after SEC simulated seconds (default: run until killed)
 *   -r       throttle to real time (default: as fast as possible)
 *
 * SIGUSR1 resets the MCU (the reset button: the firmware reboots, the TCP client stays).
 * One client at a time; when it disconnects the board keeps running and the next client is
 * accepted (a pulled cable). SIGTERM/SIGINT stop cleanly (logs flushed). On exit it prints
 * "END <cycles> <ns>" on stdout.
 */
#include <arpa/inet.h>
#include <errno.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include <simavr/avr_ioport.h>
#include <simavr/avr_uart.h>
#include <simavr/sim_avr.h>
#include <simavr/sim_elf.h>
#include <simavr/sim_vcd_file.h>

#define N_PINS 6
static avr_t *avr;
static FILE *pinlog;
static int listen_fd = -1, client_fd = -1;
static volatile sig_atomic_t stop, reset_req;
static int xon = 1;
static uint8_t inbuf[4096];
static size_t in_head, in_len;
static avr_irq_t *uart_in;

static uint64_t sim_ns(void) { return (uint64_t)((double)avr->cycle * 1e9 / (double)avr->frequency); }

static void on_signal(int sig) { (void)sig; stop = 1; }
static void on_reset(int sig) { (void)sig; reset_req = 1; }

static void pin_hook(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    int bit = (int)(intptr_t)param;
    static int last[N_PINS] = {-1, -1, -1, -1, -1, -1};
    if (last[bit] == (int)value) return;
    last[bit] = (int)value;
    if (pinlog) fprintf(pinlog, "%llu %llu D%d %u\n", (unsigned long long)avr->cycle, (unsigned long long)sim_ns(),
                        8 + bit, value ? 1u : 0u);
}

static void uart_out_hook(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)param;
    uint8_t b = (uint8_t)value;
    if (client_fd >= 0 && send(client_fd, &b, 1, MSG_NOSIGNAL) != 1) {
        close(client_fd);
        client_fd = -1;
    }
}

static void xon_hook(struct avr_irq_t *irq, uint32_t value, void *param) { (void)irq; (void)value; (void)param; xon = 1; }
static void xoff_hook(struct avr_irq_t *irq, uint32_t value, void *param) { (void)irq; (void)value; (void)param; xon = 0; }

static void poll_net(void) {
    if (client_fd < 0) {
        int fd = accept(listen_fd, NULL, NULL);
        if (fd >= 0) {
            int one = 1;
            setsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof(one));
            fcntl(fd, F_SETFL, O_NONBLOCK);
            client_fd = fd;
            in_head = in_len = 0;
        }
    }
    if (client_fd >= 0 && in_len == 0) {
        ssize_t n = recv(client_fd, inbuf, sizeof(inbuf), 0);
        if (n > 0) {
            in_head = 0;
            in_len = (size_t)n;
        } else if (n == 0 || (errno != EAGAIN && errno != EWOULDBLOCK)) {
            close(client_fd);
            client_fd = -1;
        }
    }
    while (in_len > 0 && xon) {
        avr_raise_irq(uart_in, inbuf[in_head++]);
        in_len--;
    }
}

int main(int argc, char **argv) {
    const char *elf = NULL, *logf = NULL, *vcdf = NULL;
    int port = 0, throttle = 0;
    double tmax = 0;
    int c;
    while ((c = getopt(argc, argv, "f:p:l:v:t:r")) != -1) {
        switch (c) {
        case 'f': elf = optarg; break;
        case 'p': port = atoi(optarg); break;
        case 'l': logf = optarg; break;
        case 'v': vcdf = optarg; break;
        case 't': tmax = atof(optarg); break;
        case 'r': throttle = 1; break;
        default: fprintf(stderr, "usage: %s -f firmware.elf [-p port] [-l pins.log] [-v trace.vcd] [-t sec] [-r]\n", argv[0]); return 2;
        }
    }
    if (!elf) { fprintf(stderr, "tclemu: -f firmware.elf is required\n"); return 2; }

    elf_firmware_t fw;
    memset(&fw, 0, sizeof(fw));
    if (elf_read_firmware(elf, &fw) != 0) { fprintf(stderr, "tclemu: cannot read %s\n", elf); return 1; }
    strcpy(fw.mmcu, "atmega328p");
    fw.frequency = 16000000;
    avr = avr_make_mcu_by_name(fw.mmcu);
    if (!avr) { fprintf(stderr, "tclemu: no atmega328p in this simavr\n"); return 1; }
    avr_init(avr);
    avr->log = LOG_WARNING;
    avr_load_firmware(avr, &fw);

    uint32_t flags = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    flags &= ~(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POLL_SLEEP);
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), uart_out_hook, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), xon_hook, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF), xoff_hook, NULL);

    if (logf && !(pinlog = fopen(logf, "w"))) { perror(logf); return 1; }
    avr_vcd_t vcd;
    for (int b = 0; b < N_PINS; b++)
        avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), b), pin_hook, (void *)(intptr_t)b);
    if (vcdf) {
        avr_vcd_init(avr, vcdf, &vcd, 1000);
        for (int b = 0; b < N_PINS; b++) {
            char name[8];
            snprintf(name, sizeof(name), "D%d", 8 + b);
            avr_vcd_add_signal(&vcd, avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), b), 1, name);
        }
        avr_vcd_start(&vcd);
    }

    listen_fd = socket(AF_INET, SOCK_STREAM, 0);
    int one = 1;
    setsockopt(listen_fd, SOL_SOCKET, SO_REUSEADDR, &one, sizeof(one));
    struct sockaddr_in sa;
    memset(&sa, 0, sizeof(sa));
    sa.sin_family = AF_INET;
    sa.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    sa.sin_port = htons((uint16_t)port);
    if (bind(listen_fd, (struct sockaddr *)&sa, sizeof(sa)) != 0 || listen(listen_fd, 1) != 0) { perror("bind"); return 1; }
    socklen_t sl = sizeof(sa);
    getsockname(listen_fd, (struct sockaddr *)&sa, &sl);
    fcntl(listen_fd, F_SETFL, O_NONBLOCK);
    printf("PORT %d\n", ntohs(sa.sin_port));
    fflush(stdout);

    signal(SIGTERM, on_signal);
    signal(SIGINT, on_signal);
    signal(SIGUSR1, on_reset);
    struct timespec w0;
    clock_gettime(CLOCK_MONOTONIC, &w0);
    uint64_t next_poll = 0;
    int state = cpu_Running;
    while (!stop && state != cpu_Done && state != cpu_Crashed) {
        state = avr_run(avr);
        if (avr->cycle >= next_poll) {
            next_poll = avr->cycle + 1600;   /* every 100 us of simulated time */
            poll_net();
            if (reset_req) {
                reset_req = 0;
                uint64_t c = avr->cycle;
                avr_reset(avr);
                avr->cycle = c;              /* keep simulated time monotonic across the reset */
                xon = 1;
            }
            if (tmax > 0 && (double)avr->cycle / avr->frequency >= tmax) break;
            if (throttle) {
                struct timespec w;
                clock_gettime(CLOCK_MONOTONIC, &w);
                double wall = (w.tv_sec - w0.tv_sec) + 1e-9 * (w.tv_nsec - w0.tv_nsec);
                double sim = (double)avr->cycle / avr->frequency;
                if (sim > wall) usleep((useconds_t)((sim - wall) * 1e6));
            }
        }
    }
    if (vcdf) avr_vcd_close(&vcd);
    if (pinlog) fclose(pinlog);
    printf("END %llu %llu %d\n", (unsigned long long)avr->cycle, (unsigned long long)sim_ns(), state);
    fflush(stdout);
    if (client_fd >= 0) close(client_fd);
    return 0;
}
