/*
 * vmcu_gdb.c: simavr's GDB server, listening on --gdb-host (127.0.0.1 by default) instead
 * of on every interface.
 *
 * simavr 1.6's avr_gdb_init() binds its listening socket to INADDR_ANY itself and takes no
 * address: an unauthenticated debugger that reads and writes all of the AVR's memory would
 * be open to the network. So hil-vmcu defines bind() itself. libsimavr.so's call resolves
 * here (the executable comes first in the dynamic linker's search); while avr_gdb_init()
 * runs, the address it asks for is replaced by --gdb-host's, before the socket is bound,
 * and every other bind() is passed on unchanged. start_gdb() checks that the call did come
 * here and refuses to go on otherwise (a simavr linked in statically, say).
 *
 * No _GNU_SOURCE in this file: with it, glibc declares bind() with a transparent union
 * argument that this definition would not match.
 */
#include <arpa/inet.h>
#include <errno.h>
#include <netdb.h>
#include <netinet/in.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/syscall.h>
#include <unistd.h>

#include "sim_avr.h"
#include "sim_gdb.h"

#include "vmcu.h"
#include "vmcu_gdb.h"
#include "vmcu_log.h"

static struct sockaddr_in gdb_addr;
static int in_gdb_init; /* avr_gdb_init() is running */
static int bound_here;  /* its bind() came here */
static int bind_errno;

int bind(int fd, const struct sockaddr *addr, socklen_t len)
{
	if (in_gdb_init && addr && addr->sa_family == AF_INET &&
	    len >= (socklen_t)sizeof(struct sockaddr_in)) {
		struct sockaddr_in a = gdb_addr;
		a.sin_port = ((const struct sockaddr_in *)addr)->sin_port;
		addr = (const struct sockaddr *)&a;
		bound_here = 1;
		int r = (int)syscall(SYS_bind, fd, addr, (socklen_t)sizeof(a));
		bind_errno = r ? errno : 0;
		return r;
	}
	return (int)syscall(SYS_bind, fd, addr, len);
}

/* --gdb-host as an IPv4 address: a dotted quad or a name that resolves to one */
static void resolve_host(const char *host)
{
	gdb_addr.sin_family = AF_INET;
	if (inet_pton(AF_INET, host, &gdb_addr.sin_addr) == 1)
		return;
	struct addrinfo hints = {.ai_family = AF_INET, .ai_socktype = SOCK_STREAM}, *res = NULL;
	int err = getaddrinfo(host, NULL, &hints, &res);
	if (err || !res)
		die(EXIT_USAGE, "bad --gdb-host '%s': not an IPv4 address or the name of one (%s)", host,
		    err ? gai_strerror(err) : "no address");
	gdb_addr.sin_addr = ((struct sockaddr_in *)res->ai_addr)->sin_addr;
	freeaddrinfo(res);
}

void start_gdb(avr_t *avr, const char *host, int port)
{
	resolve_host(host);
	char ip[INET_ADDRSTRLEN];
	inet_ntop(AF_INET, &gdb_addr.sin_addr, ip, sizeof(ip));
	avr->gdb_port = port;
	in_gdb_init = 1;
	int r = avr_gdb_init(avr);
	in_gdb_init = 0;
	if (r == 0 && !bound_here)
		die(EXIT_RUNTIME, "the GDB server's bind() did not come through hil-vmcu: it would "
		                  "listen on every interface (is simavr linked statically?)");
	if (r != 0)
		die(EXIT_USAGE, "cannot start the GDB server on %s:%d: %s", ip, port,
		    bind_errno ? strerror(bind_errno) : "see simavr's message above");
	avr->state = cpu_Stopped;
	msg("GDB server on %s:%d: the AVR is halted until gdb continues it", ip, port);
	if ((ntohl(gdb_addr.sin_addr.s_addr) >> 24) != 127)
		msg("the GDB server has no authentication: whoever reaches %s:%d controls the AVR", ip,
		    port);
}
