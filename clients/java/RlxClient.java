import java.io.ByteArrayOutputStream;
import java.io.IOException;
import java.io.InputStream;
import java.io.OutputStream;
import java.net.Socket;
import java.nio.ByteBuffer;
import java.nio.ByteOrder;
import java.nio.charset.StandardCharsets;
import java.util.ArrayList;
import java.util.List;

/**
 * A client for rlx-rs's socket env (and RL-X's), for simulators and agents written in Java (RoboCup 3D teams).
 * One file, standard library only; the protocol is documented byte by byte in envs/PROTOCOL.md.
 *
 * <pre>
 * RlxClient client = new RlxClient("localhost", 5555, actionCount, observationCount, false);
 * client.sendObservation(firstObservation);       // after the handshake and after every episode end
 * while (running) {
 *     double[] action = client.receiveAction();   // values in [-1, 1]
 *     ...                                         // step the simulator
 *     client.sendStep(observation, reward, terminated, truncated);
 *     if (terminated || truncated) client.sendObservation(nextEpisodeFirstObservation);
 * }
 * </pre>
 *
 * Run {@code java RlxClient --demo --port 5555 [--binary]} to serve a tiny test env (see {@link #main}).
 */
public final class RlxClient implements AutoCloseable {
    private static final int BINARY_VERSION = 1;
    private static final byte KIND_OBSERVATION = 1, KIND_ACTION = 2, KIND_STEP = 3;

    private final Socket socket;
    private final java.io.BufferedInputStream in;
    private final OutputStream out;
    private final boolean binary;
    private final int observationCount;
    private final ByteArrayOutputStream pending = new ByteArrayOutputStream();

    /** The server refused this client (a wrong token, a handshake over its limits, a busy port). */
    public static final class RefusedException extends IOException {
        RefusedException(String serverMessage) {
            super("the server refused this client: " + serverMessage);
        }
    }

    /** The environment variable that holds a server's shared secret (see envs/PROTOCOL.md, "Tokens"). */
    public static final String TOKEN_VARIABLE = "RLX_SOCKET_TOKEN";

    /** A client that sends the token in {@value #TOKEN_VARIABLE}, if that is set. */
    public RlxClient(String host, int port, int actionCount, int observationCount, boolean binary) throws IOException {
        this(host, port, actionCount, observationCount, binary, System.getenv(TOKEN_VARIABLE));
    }

    /** A client that sends {@code token} (null or empty: none) as the server's shared secret. */
    public RlxClient(String host, int port, int actionCount, int observationCount, boolean binary, String token)
            throws IOException {
        this.socket = new Socket(host, port);
        this.socket.setTcpNoDelay(true);
        this.in = new java.io.BufferedInputStream(socket.getInputStream());
        this.out = socket.getOutputStream();
        this.binary = binary;
        this.observationCount = observationCount;
        String handshake = "{\"actionCount\": " + actionCount + ", \"observationCount\": " + observationCount
                + (binary ? ", \"binaryVersion\": " + BINARY_VERSION : "")
                + (token == null || token.isEmpty() ? "" : ", \"token\": " + quote(token)) + "}";
        out.write(handshake.getBytes(StandardCharsets.UTF_8));
        out.flush();
    }

    public void sendObservation(double[] observation) throws IOException {
        check(observation);
        if (binary) {
            ByteBuffer payload = little(4 * observation.length);
            for (double v : observation) payload.putFloat((float) v);
            sendFrame(KIND_OBSERVATION, payload.array());
        } else {
            send("{\"observation\": " + array(observation) + "}");
        }
    }

    public void sendStep(double[] observation, double reward, boolean terminated, boolean truncated) throws IOException {
        check(observation);
        if (!Double.isFinite(reward)) throw new IllegalArgumentException("reward " + reward + " is not finite");
        if (binary) {
            ByteBuffer payload = little(4 * observation.length + 8 + 2);
            for (double v : observation) payload.putFloat((float) v);
            payload.putDouble(reward).put((byte) (terminated ? 1 : 0)).put((byte) (truncated ? 1 : 0));
            sendFrame(KIND_STEP, payload.array());
        } else {
            send("{\"observation\": " + array(observation) + ", \"reward\": " + reward + ", \"terminated\": "
                    + terminated + ", \"truncated\": " + truncated + "}");
        }
    }

    /** The next action, each value in [-1, 1]. */
    public double[] receiveAction() throws IOException {
        if (binary && !refusalPending()) {
            byte[] header = readExactly(4);
            int length = ByteBuffer.wrap(header).order(ByteOrder.LITTLE_ENDIAN).getInt();
            byte[] body = readExactly(length);
            if (body[0] != KIND_ACTION) throw new IOException("expected an action frame, got kind " + body[0]);
            ByteBuffer payload = ByteBuffer.wrap(body, 1, length - 1).order(ByteOrder.LITTLE_ENDIAN);
            double[] action = new double[(length - 1) / 4];
            for (int i = 0; i < action.length; i++) action[i] = payload.getFloat();
            return action;
        }
        String message = readJsonObject();
        if (message.contains("\"error\"") && !message.contains("\"action\""))
            throw new RefusedException(message);
        int key = message.indexOf("\"action\"");
        int open = message.indexOf('[', key), close = message.indexOf(']', open);
        if (key < 0 || open < 0 || close < 0) throw new IOException("no action array in " + message);
        String body = message.substring(open + 1, close).trim();
        if (body.isEmpty()) return new double[0];
        String[] parts = body.split(",");
        double[] action = new double[parts.length];
        for (int i = 0; i < parts.length; i++) action[i] = Double.parseDouble(parts[i].trim());
        return action;
    }

    @Override
    public void close() throws IOException {
        socket.close();
    }

    private void check(double[] observation) {
        if (observation.length != observationCount)
            throw new IllegalArgumentException("observation of " + observation.length + " values, the handshake said " + observationCount);
        for (double v : observation)
            if (!Double.isFinite(v)) throw new IllegalArgumentException("observation value " + v + " is not finite");
    }

    /**
     * A refusal is JSON even in binary mode (it comes before framing starts); an action frame's length prefix
     * starts with the bytes {"e only for frames over 6.6 MB, so the first three bytes tell them apart.
     */
    private boolean refusalPending() throws IOException {
        if (!in.markSupported()) return false;
        in.mark(3);
        byte[] first = new byte[3];
        int got = 0;
        while (got < 3) {
            int read = in.read(first, got, 3 - got);
            if (read < 0) break;
            got += read;
        }
        in.reset();
        return got == 3 && first[0] == '{' && first[1] == '"' && first[2] == 'e';
    }

    /** A JSON string literal of {@code text}. */
    private static String quote(String text) {
        StringBuilder quoted = new StringBuilder("\"");
        for (char c : text.toCharArray()) {
            if (c == '"' || c == '\\') quoted.append('\\').append(c);
            else if (c < 0x20) quoted.append(String.format("\\u%04x", (int) c));
            else quoted.append(c);
        }
        return quoted.append('"').toString();
    }

    private static ByteBuffer little(int size) {
        return ByteBuffer.allocate(size).order(ByteOrder.LITTLE_ENDIAN);
    }

    private static String array(double[] values) {
        StringBuilder text = new StringBuilder("[");
        for (int i = 0; i < values.length; i++) text.append(i == 0 ? "" : ", ").append(values[i]);
        return text.append(']').toString();
    }

    private void send(String json) throws IOException {
        out.write(json.getBytes(StandardCharsets.UTF_8));
        out.flush();
    }

    private void sendFrame(byte kind, byte[] payload) throws IOException {
        ByteBuffer frame = little(5 + payload.length);
        frame.putInt(payload.length + 1).put(kind).put(payload);
        out.write(frame.array());
        out.flush();
    }

    private byte[] readExactly(int n) throws IOException {
        byte[] bytes = new byte[n];
        for (int done = 0; done < n; ) {
            int read = in.read(bytes, done, n - done);
            if (read < 0) throw new IOException("the server closed the connection");
            done += read;
        }
        return bytes;
    }

    /** One JSON object off the stream, by matching braces outside strings (no framing on the wire). */
    private String readJsonObject() throws IOException {
        pending.reset();
        int depth = 0;
        boolean inString = false, escaped = false, started = false;
        while (true) {
            int b = in.read();
            if (b < 0) throw new IOException("the server closed the connection");
            if (!started && Character.isWhitespace(b)) continue;
            started = true;
            pending.write(b);
            if (inString) {
                if (escaped) escaped = false;
                else if (b == '\\') escaped = true;
                else if (b == '"') inString = false;
            } else if (b == '"') inString = true;
            else if (b == '{') depth++;
            else if (b == '}' && --depth == 0) return pending.toString(StandardCharsets.UTF_8);
        }
    }

    /**
     * A tiny deterministic env for round-trip tests: observation = [step in episode, first action value],
     * reward = first action value, every episode truncated after 5 steps. Args: --demo --port P [--binary]
     * [--host H]. Stops when the server closes the connection.
     */
    public static void main(String[] args) throws IOException {
        String host = "localhost";
        int port = 5555;
        boolean binary = false, demo = false;
        String token = System.getenv(TOKEN_VARIABLE);
        for (int i = 0; i < args.length; i++) {
            switch (args[i]) {
                case "--host": host = args[++i]; break;
                case "--port": port = Integer.parseInt(args[++i]); break;
                case "--binary": binary = true; break;
                case "--token": token = args[++i]; break;
                case "--demo": demo = true; break;
                default: throw new IllegalArgumentException("unknown argument " + args[i]);
            }
        }
        if (!demo) {
            System.err.println("usage: java RlxClient --demo --port P [--binary] [--host H] [--token T]");
            System.exit(2);
        }
        try (RlxClient client = new RlxClient(host, port, 1, 2, binary, token)) {
            int step = 0;
            client.sendObservation(new double[] {0, 0});
            while (true) {
                double[] action = client.receiveAction();
                step++;
                boolean truncated = step == 5;
                client.sendStep(new double[] {step, action[0]}, action[0], false, truncated);
                if (truncated) {
                    step = 0;
                    client.sendObservation(new double[] {0, 0});
                }
            }
        } catch (RefusedException refused) {
            System.err.println("RlxClient: " + refused.getMessage());
            System.exit(1);
        } catch (IOException closed) {
            // training ended: the server closed the connection
        }
    }
}
